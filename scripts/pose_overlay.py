"""The pose stage on the astronaut (scikit-image's photo, photo only): the bundled default's
answer without the refinement (left) and with it (right), the mesh over the photo, the person
model's landmarks as green dots and the answer's projected joints as red crosses.

    python scripts/pose_overlay.py --out docs/img/astronaut_pose.jpg
"""
from __future__ import annotations

import argparse

import cv2
import numpy as np

from hoitg.core.bundle.bundle import Bundle
from hoitg.core.common.geometry import project_points
from hoitg.core.common.joints import BLAZEPOSE_NAMES, landmark_joint_pairs
from hoitg.core.common.render import overlay
from hoitg.core.reconstructor import Reconstructor
from hoitg.core.request.request import Request
from hoitg.core.runtime.runtime import Runtime
from hoitg.core.masks.segment import build_chain
from hoitg.service.settings import default_export_dir


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--export", default=str(default_export_dir()), help="bundle (default: %(default)s)")
    ap.add_argument("--out", default="docs/img/astronaut_pose.jpg", help="image to write (default: %(default)s)")
    a = ap.parse_args()
    from skimage import data

    rgb = data.astronaut()
    jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
    b = Bundle.load(a.export)
    rec = Reconstructor(b, Runtime(b, 2), build_chain(b, threads=2))
    panels = []
    for mode in ("none", "all"):
        # the landmarks are found for both panels (refine=none alone would not ask the person model for them)
        p = rec.prepare(Request(image=jpg, object="backpack", refine="all"))
        p.mode = mode
        out = rec.runtime.run(p.prep.crop[None], np.array([p.object_id]))
        res = rec.finish(p, {k: v[0] for k, v in out.items()})
        info = p.info
        f, c = res.camera.focal_px, res.camera.principal_px
        img = overlay(rgb, [(res.human_vertices, res.human_faces, (90, 140, 230))], f, c, alpha=0.5)
        j = np.asarray(res.joints)
        uv = project_points(j, f, c)
        lm = np.asarray(info["person"]["landmarks_px"])
        errs = []
        for i, jj in landmark_joint_pairs(BLAZEPOSE_NAMES):
            if lm[i, 2] < 0.5 or not (0 <= lm[i, 0] < rgb.shape[1] and 0 <= lm[i, 1] < rgb.shape[0]):
                continue
            p, q = tuple(int(round(v)) for v in lm[i, :2]), tuple(int(round(v)) for v in uv[jj])
            cv2.line(img, p, q, (255, 255, 0), 1, cv2.LINE_AA)
            cv2.circle(img, p, 4, (0, 220, 0), -1, cv2.LINE_AA)
            cv2.drawMarker(img, q, (230, 30, 30), cv2.MARKER_CROSS, 10, 2)
            errs.append(np.linalg.norm(uv[jj] - lm[i, :2]))
        label = f"refine={mode}: {np.mean(errs):.1f} px"
        cv2.putText(img, label, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
        print(label, "pose_source:", res.human_fit["pose_source"])
        panels.append(img)
    cv2.imwrite(a.out, cv2.cvtColor(np.concatenate(panels, 1), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
    print("wrote", a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
