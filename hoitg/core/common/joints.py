"""The names of the paper's 73 joints (52 SMPL-H joints + 21 vertex keypoints, smplx's order) and how
2D landmark sets map onto them. Torch-free: the service and the model side both read it."""

SMPLH_JOINT_NAMES = [
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist",
] + [
    f"{side}_{finger}{k}"
    for side in ("left", "right")
    for finger in ("index", "middle", "pinky", "ring", "thumb")
    for k in (1, 2, 3)
]
# each joint's parent in the kinematic tree (-1: the root)
SMPLH_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19] + [
    p for wrist in (20, 21) for f in range(5)
    for p in (wrist, 22 + (wrist - 20) * 15 + 3 * f, 23 + (wrist - 20) * 15 + 3 * f)
]
KEYPOINT_NAMES = [
    "nose", "right_eye", "left_eye", "right_ear", "left_ear",
    "left_big_toe", "left_small_toe", "left_heel",
    "right_big_toe", "right_small_toe", "right_heel",
    "left_thumb_tip", "left_index_tip", "left_middle_tip", "left_ring_tip", "left_pinky_tip",
    "right_thumb_tip", "right_index_tip", "right_middle_tip", "right_ring_tip", "right_pinky_tip",
]
JOINT_NAMES = SMPLH_JOINT_NAMES + KEYPOINT_NAMES

# 2D landmark sets a request may carry (``keypoints``) or the person model gives (BlazePose-33),
# name -> the 73-joint name it observes. Hips: the landmark sits on the hip's surface, a few cm
# from SMPL's hip joint; finger landmarks are left out (too unreliable at photo scale).
BLAZEPOSE_NAMES = [
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
]
COCO17_NAMES = [
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
    "right_ankle",
]
_SAME = ["nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder", "left_elbow",
         "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee", "right_knee",
         "left_ankle", "right_ankle", "left_heel", "right_heel"]
TO_JOINT = dict({n: n for n in _SAME}, left_foot_index="left_big_toe", right_foot_index="right_big_toe")


def landmark_joint_pairs(names: list[str]) -> list[tuple[int, int]]:
    """(landmark index, 73-joint index) for the landmarks of ``names`` that map to a joint."""
    return [(i, JOINT_NAMES.index(TO_JOINT[n])) for i, n in enumerate(names) if n in TO_JOINT]
