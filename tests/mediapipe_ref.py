"""Run by tests/test_person.py inside .venv-mediapipe (mediapipe==0.10.14, not in the project's
venv: it drags jax and a second OpenCV): MediaPipe's own pose answer for a photo.

usage: python tests/mediapipe_ref.py PHOTO OUT.npz   (PHOTO "astronaut": scikit-image's photo)
"""
import sys

import numpy as np


def main(photo: str, out: str) -> None:
    import mediapipe as mp

    if photo == "astronaut":
        from skimage import data

        rgb = data.astronaut()
    else:
        import cv2

        rgb = cv2.cvtColor(cv2.imread(photo), cv2.COLOR_BGR2RGB)
    h, w = rgb.shape[:2]
    with mp.solutions.pose.Pose(static_image_mode=True, model_complexity=1, enable_segmentation=True) as pose:
        r = pose.process(rgb)
    if r.pose_landmarks is None:
        np.savez(out, found=False)
        return
    lm = np.array([[p.x * w, p.y * h, p.visibility] for p in r.pose_landmarks.landmark])
    wl = np.array([[p.x, p.y, p.z] for p in r.pose_world_landmarks.landmark])
    np.savez(out, found=True, landmarks=lm, world=wl, mask=r.segmentation_mask, version=mp.__version__)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
