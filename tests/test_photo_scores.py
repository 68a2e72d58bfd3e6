"""The numbers ``hoitg evaluate --photos`` reports from an answer alone (model/training/photos.py), on made-up
answers whose values are known: the landmark error over the person model's surest landmarks, the torso's
lean in depth."""
import numpy as np
import pytest

from hoitg.core.common.geometry import project_points
from hoitg.core.common.joints import BLAZEPOSE_NAMES, JOINT_NAMES, landmark_joint_pairs
from hoitg.model.training.photos import landmark_agreement_px, torso_lean_deg

FOCAL, PRINCIPAL = [1200.0, 1200.0], [640.0, 480.0]


def _joints(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.4, 0.4, len(JOINT_NAMES)), rng.uniform(-0.8, 0.8, len(JOINT_NAMES)),
                            rng.uniform(2.8, 3.2, len(JOINT_NAMES))])


def test_the_landmark_error_counts_only_the_surest_landmarks():
    joints = _joints()
    pairs = landmark_joint_pairs(BLAZEPOSE_NAMES)
    uv = project_points(joints[[j for _, j in pairs]], FOCAL, PRINCIPAL)
    rows = [[0.0, 0.0, 0.0] for _ in BLAZEPOSE_NAMES]
    sure = 0
    for k, (i, _) in enumerate(pairs):
        if k % 3:  # two in three are sure and 5 px off (a 3-4-5 triangle) ...
            rows[i] = [uv[k, 0] + 3.0, uv[k, 1] - 4.0, 0.95]
            sure += 1
        else:  # ... the rest far off but below the visibility that counts
            rows[i] = [uv[k, 0] + 80.0, uv[k, 1], 0.85]
    person = {"landmarks_px": rows}
    assert sure >= 6
    assert abs(landmark_agreement_px(joints, person, FOCAL, PRINCIPAL) - 5.0) < 1e-9
    # every landmark counted: the far ones pull the mean up
    assert landmark_agreement_px(joints, person, FOCAL, PRINCIPAL, min_visibility=0.5) > 20
    assert landmark_agreement_px(joints, None, FOCAL, PRINCIPAL) is None
    assert landmark_agreement_px(joints, {"landmarks_px": [[0, 0, 0.2]] * 33}, FOCAL, PRINCIPAL) is None


def test_the_torso_lean_is_the_angle_seen_from_the_side():
    joints = np.zeros((len(JOINT_NAMES), 3))
    joints[:, 2] = 3.0
    joints[JOINT_NAMES.index("neck")] = [0.0, -0.5, 3.0]  # upright: the neck straight above the pelvis (y down)
    world = np.zeros((33, 3))
    lean = np.radians(25.0)
    for name, x in (("left_shoulder", 0.2), ("right_shoulder", -0.2)):  # shoulders 0.5 m up, leaning 25 degrees
        world[BLAZEPOSE_NAMES.index(name)] = [x, -0.5 * np.cos(lean), 0.5 * np.sin(lean)]
    for name, x in (("left_hip", 0.1), ("right_hip", -0.1)):
        world[BLAZEPOSE_NAMES.index(name)] = [x, 0.0, 0.0]
    assert abs(torso_lean_deg(joints, {"world_landmarks_m": world.tolist()}) - 25.0) < 0.01
    # a sideways tilt (x) is not a lean in depth
    world[BLAZEPOSE_NAMES.index("left_shoulder"), 0] += 0.3
    world[BLAZEPOSE_NAMES.index("right_shoulder"), 0] += 0.3
    assert abs(torso_lean_deg(joints, {"world_landmarks_m": world.tolist()}) - 25.0) < 0.01
    assert torso_lean_deg(joints, {"landmarks_px": []}) is None


def test_the_object_tilt_is_its_up_axis_from_the_nearer_vertical():
    from hoitg.core.common.work_grid import rotation_from_vector
    from hoitg.model.training.photos import object_tilt_deg

    joints = np.zeros((len(JOINT_NAMES), 3))
    joints[:, 2] = 3.0
    joints[JOINT_NAMES.index("neck")] = [0.0, -0.5, 3.0]  # the person upright (y down)
    assert object_tilt_deg("chairblack", np.eye(3), joints) == 0.0
    turned = rotation_from_vector(np.array([0.0, 0.0, np.radians(40.0)]))  # rolled 40 degrees in the image
    assert abs(object_tilt_deg("chairblack", turned, joints) - 40.0) < 0.05
    upside_down = rotation_from_vector(np.array([np.pi, 0.0, 0.0]))
    assert abs(object_tilt_deg("boxmedium", upside_down, joints) - 180.0) < 0.05
    # a person leaning 30 degrees the same way: the object along the person's vertical is upright
    joints[JOINT_NAMES.index("neck")] = [0.5 * np.sin(np.radians(-30.0)), -0.5 * np.cos(np.radians(30.0)), 3.0]
    along = rotation_from_vector(np.array([0.0, 0.0, np.radians(-30.0)]))  # its up: (sin -30, -cos 30, 0)
    assert object_tilt_deg("chairblack", along, joints) < 0.05
    assert abs(object_tilt_deg("chairblack", np.eye(3), joints) - 0.0) < 0.05  # and the camera's still counts
    assert abs(object_tilt_deg("chairblack", turned, joints) - 40.0) < 0.05  # 40 from the camera's, 70 from his
    assert object_tilt_deg("basketball", upside_down, joints) is None  # a sphere has no up


def test_photos_evaluated_from_a_wrong_start(tmp_path):
    """``hoitg evaluate --photos DIR --start random``: the masks-given request starts from a wrong object pose. On the
    shipped sample (a render, as a made-up case) the network's answer scored as it is loses its object when the start
    is wrong; with the fits the object comes back onto its mask and to the hand, as from the network's start."""
    import json
    import shutil
    from pathlib import Path

    import cv2

    from hoitg.model.training.photos import evaluate_photos

    sample = Path(__file__).resolve().parents[1] / "docs" / "sample"
    case = tmp_path / "sample"
    case.mkdir()
    for f in ("photo.jpg", "human_mask.png", "object_mask.png"):
        shutil.copy(sample / f, case / f)
    ys, xs = np.nonzero(cv2.imread(str(sample / "object_mask.png"), cv2.IMREAD_GRAYSCALE) > 127)
    box = [int(xs.min()), int(ys.min()), int(np.ptp(xs)) + 1, int(np.ptp(ys)) + 1]
    (case / "case.json").write_text(json.dumps({"object": "stool", "object_box": box, "contact": ["any_hand"]}))
    got = {}
    for refine in ("none", "all"):
        for start in ("network", "random"):
            res = evaluate_photos(tmp_path, Path("exports/default"), refine=refine, box_only=False, progress=False,
                                  start=start)
            assert res["start"] == start
            got[refine, start] = res["cases"][0]
    # refine=none is the start itself: the network's object overlaps its mask, the wrong start's barely
    assert got["none", "network"]["object_mesh_iou"] > 0.25
    assert got["none", "random"]["object_mesh_iou"] < got["none", "network"]["object_mesh_iou"] - 0.15
    assert got["none", "random"]["contact_cm"] > 15
    # the fits recover it: within 0.05 of the answer from the network's start, at the hand
    assert abs(got["all", "random"]["object_mesh_iou"] - got["all", "network"]["object_mesh_iou"]) < 0.05
    assert got["all", "random"]["contact_cm"] < 5
    with pytest.raises(ValueError, match=r"start must be one of network\|random"):
        evaluate_photos(tmp_path, Path("exports/default"), start="elsewhere", box_only=False, progress=False)
