"""The paper's 73 joints: 52 SMPL-H joints and 21 vertex keypoints, in smplx's order.

Torch-free; shared by every body model. Camera frame (OpenCV): x right, y down,
z forward, metres, relative to the pelvis (joint 0).
"""
from hoitg.core.common.joints import JOINT_NAMES, KEYPOINT_NAMES, SMPLH_JOINT_NAMES, SMPLH_PARENTS  # noqa: F401

NUM_BODY_JOINTS = 52
NUM_JOINTS = 73
assert len(SMPLH_JOINT_NAMES) == 52 and len(KEYPOINT_NAMES) == 21 and len(SMPLH_PARENTS) == 52

# The 20 joints of the hand PositionNet (Hand4Whole): Thumb_1..4, Index_1..4, Middle_1..4,
# Ring_1..4, Pinky_1..4, where _4 is the tip; per side, taken from the 73 by name.
HAND_POSITION_JOINTS = [
    f"{{side}}_{finger}{k}" if k < 4 else f"{{side}}_{finger}_tip"
    for finger in ("thumb", "index", "middle", "ring", "pinky") for k in (1, 2, 3, 4)
]
# Index of the MCP joints (Index_1, Middle_1, Ring_1, Pinky_1) in that order.
HAND_MCP_INDICES = (4, 8, 12, 16)
# The 25 body joints of the init stage's PositionNet (Hand4Whole's body joint set),
# taken from the 73 by name.
POSITION_NET_BODY_JOINTS = [
    "pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "neck", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_big_toe", "left_small_toe", "left_heel",
    "right_big_toe", "right_small_toe", "right_heel", "left_ear", "right_ear",
    "left_eye", "right_eye", "nose",
]
assert len(POSITION_NET_BODY_JOINTS) == 25

# Anny bone whose head is each SMPL-H joint. Bones not named here move rigidly with
# the nearest named ancestor (their skinning weights are merged into it); all toe
# bones go to the foot joint, whose pivot is the mean of the five toe-base heads.
ANNY_BONE_FOR_JOINT = {
    "pelvis": "root", "left_hip": "upperleg01.L", "right_hip": "upperleg01.R",
    "spine1": "spine04", "left_knee": "lowerleg01.L", "right_knee": "lowerleg01.R",
    "spine2": "spine02", "left_ankle": "foot.L", "right_ankle": "foot.R", "spine3": "spine01",
    "left_foot": "toe*-1.L", "right_foot": "toe*-1.R", "neck": "neck01",
    "left_collar": "clavicle.L", "right_collar": "clavicle.R", "head": "head",
    "left_shoulder": "upperarm01.L", "right_shoulder": "upperarm01.R",
    "left_elbow": "lowerarm01.L", "right_elbow": "lowerarm01.R",
    "left_wrist": "wrist.L", "right_wrist": "wrist.R",
}
_ANNY_FINGER = {"thumb": 1, "index": 2, "middle": 3, "ring": 4, "pinky": 5}
for _side, _s in (("left", "L"), ("right", "R")):
    for _finger, _n in _ANNY_FINGER.items():
        for _k in (1, 2, 3):
            ANNY_BONE_FOR_JOINT[f"{_side}_{_finger}{_k}"] = f"finger{_n}-{_k}.{_s}"
# Keypoints: Anny's own COCO regressors where they exist, else the vertex of the
# last finger bone farthest from its head (the finger tip).
ANNY_KEYPOINT_SOURCE = {
    "nose": "coco:nose", "right_eye": "coco:right_eye", "left_eye": "coco:left_eye",
    "right_ear": "coco:right_ear", "left_ear": "coco:left_ear",
    "left_big_toe": "coco:left_big_toe", "left_small_toe": "coco:left_small_toe",
    "left_heel": "coco:left_heel", "right_big_toe": "coco:right_big_toe",
    "right_small_toe": "coco:right_small_toe", "right_heel": "coco:right_heel",
}
for _side, _s in (("left", "L"), ("right", "R")):
    for _finger, _n in _ANNY_FINGER.items():
        ANNY_KEYPOINT_SOURCE[f"{_side}_{_finger}_tip"] = f"tip:finger{_n}-3.{_s}"
