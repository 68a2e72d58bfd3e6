"""The clothes stage: the body's surface moved out along its normals to the person's mask, per body part.

Scenes are made here: the shipped body (Anny) standing with its arms out, seen by a camera; the person's "mask" is
the silhouette of the same body with its surface moved out by a known amount (a garment), or of the body with an
arm moved (a pose error, which must not be read as clothes)."""
import cv2
import numpy as np
import pytest

from hoitg.core.common.body import SHIPPED, BodyLBS
from hoitg.core.common.geometry import axis_angle_to_matrix
from hoitg.core.common.joints import JOINT_NAMES
from hoitg.core.common.work_grid import View, masked_iou, silhouette, vertex_normals
from hoitg.core.fit.clothes import CLOTHES_CLEARANCE_M, CLOTHES_MAX_M, fit_clothes, part_weights, pressed

F, C = np.array([900.0, 900.0]), np.array([320.0, 320.0])
VIEW = View.from_answer((0.0, 0.0, 640.0), F, C, size=192)
VALID = np.ones((192, 192), bool)


@pytest.fixture(scope="module")
def body():
    return BodyLBS.from_npz(SHIPPED["anny"], "anny")


def posed(body, arm_turn=None):
    """The body upright 3 m in front of the camera, arms lowered 45 degrees (they stand clear of the torso);
    ``arm_turn``: an extra turn of the left shoulder (axis-angle)."""
    w = np.zeros((52, 3))
    w[0] = [np.pi, 0, 0]
    w[JOINT_NAMES.index("left_shoulder")] = [0, 0, -0.6]
    w[JOINT_NAMES.index("right_shoulder")] = [0, 0, 0.6]
    rot = axis_angle_to_matrix(w)
    if arm_turn is not None:
        k = JOINT_NAMES.index("left_shoulder")
        rot[k] = axis_angle_to_matrix(np.asarray(arm_turn, float)) @ rot[k]
    v, _ = body.forward(np.zeros(10), rot)
    return v + [0.0, 0.0, 3.0]


def photo_mask(v, faces):
    """A person's mask as a photo's reaches the work grid: drawn 4x finer, then area-averaged (> 0.5), as
    ``View.to_work`` reduces a photo's mask; the grid's own drawing of a mesh is half a pixel wider."""
    fine = View.from_answer((0.0, 0.0, 640.0), F, C, size=4 * 192)
    m = silhouette(v, faces, fine).astype(np.float32)
    return cv2.resize(m, (192, 192), interpolation=cv2.INTER_AREA) > 0.5


def clothes_for(body, v, mask, ow=None):
    n = vertex_normals(v, body.faces)
    return fit_clothes(v, n, part_weights(body), silhouette(v, body.faces, VIEW), mask, ow, VALID, VIEW), n


def test_a_known_garment_thickness_is_recovered(body):
    v = posed(body)
    n = vertex_normals(v, body.faces)
    for thick in (0.015, 0.025):
        mask = photo_mask(v + thick * n, body.faces)
        c, _ = clothes_for(body, v, mask)
        told = c.offsets_m[c.offsets_m > 0]
        assert len(told) >= 10  # most parts make some of the outline
        # each part's offset within 6 mm of the truth (a work pixel is 11 mm at 3 m here), their median within 3 mm
        assert np.all(np.abs(told - thick) < 0.006), (thick, np.round(told * 100, 2))
        assert abs(np.median(told) - thick) < 0.003
        clothed = v + c.per_vertex_m[:, None] * n
        before = masked_iou(silhouette(v, body.faces, VIEW), mask, None, VALID)
        after = masked_iou(silhouette(clothed, body.faces, VIEW), mask, None, VALID)
        assert after > before + 0.05 and after > 0.9, (before, after)


def test_a_garment_thicker_than_any_is_held_at_the_largest():
    assert CLOTHES_MAX_M <= 0.04  # a coat, not a second person


def test_a_body_that_fills_its_mask_gets_no_clothes(body):
    v = posed(body)
    c, _ = clothes_for(body, v, photo_mask(v, body.faces))
    assert c.offsets_m.max() < 0.004  # under half a work pixel's worth


def test_an_arm_the_pose_put_beside_its_mask_is_not_read_as_clothes(body):
    v = posed(body)
    moved = posed(body, arm_turn=[0, 0, -0.25])  # the mask's left arm 14 degrees further out: 12 cm at the hand
    c, _ = clothes_for(body, v, photo_mask(moved, body.faces))
    for name in ("left_elbow", "left_wrist"):
        assert c.offsets_m[JOINT_NAMES.index(name)] < 0.004, name  # one side outside the mask: no margin all round


def test_where_the_object_hides_the_person_nothing_is_read(body):
    v = posed(body)
    n = vertex_normals(v, body.faces)
    mask = photo_mask(v + 0.025 * n, body.faces)
    ow = np.zeros_like(mask)
    ow[:, 96:] = True  # an object over the right half of the grid: the person may go on under it
    hw = mask & ~ow
    c, _ = clothes_for(body, v, hw, ow)
    uv = VIEW.project(v)
    right = uv[:, 0] > 100
    # the right half's vertices are clothed as the left half's (the cut at the object's edge is not the body's)
    assert abs(np.median(c.per_vertex_m[right]) - np.median(c.per_vertex_m[~right])) < 0.005


def test_a_garment_is_pressed_flat_where_an_object_touches_or_sinks_into_the_body(body):
    v = posed(body)
    n = vertex_normals(v, body.faces)
    off = np.full(len(v), 0.02)
    belly = int(np.argmin(v[:, 2] + 10 * np.abs(v[:, 0]) + 10 * np.abs(v[:, 1] - v[:, 1].mean())))
    # object points 1 cm in front of the belly: the garment there ends 5 mm from them
    touch = v[belly] + 0.01 * n[belly] + np.random.default_rng(0).normal(size=(200, 3)) * [0.01, 0.01, 0.0]
    out = pressed(off, v, n, touch)
    gap = np.linalg.norm(v[belly] - touch, axis=1).min()
    assert out[belly] <= gap - CLOTHES_CLEARANCE_M + 1e-9
    far = np.linalg.norm(v - v[belly], axis=1) > 0.2
    assert np.all(out[far] == 0.02)  # away from the object the garment keeps its thickness
    # an object point 1 cm inside the belly: the vertices around it stay, so it sinks no deeper
    sunk = v[belly] - 0.01 * n[belly]
    out = pressed(off, v, n, sunk[None])
    depth_before = np.linalg.norm(v - sunk, axis=1).min()
    depth_after = np.linalg.norm(v + out[:, None] * n - sunk, axis=1).min()
    assert depth_after <= depth_before + 1e-9
    assert np.all(out[np.linalg.norm(v - sunk, axis=1) < 0.01 + CLOTHES_MAX_M] == 0.0)


def test_the_served_answer_is_clothed_after_the_object_is_placed(monkeypatch):
    """The shipped sample (a person on a stool, both masks) through the served path with ``refine=all``, with and
    without the clothes stage: the object's answer and the joints are the same to the bit (the garment is
    fitted after the object, and pressed flat under it), the person's mesh agrees better with its mask, and the
    report says by how much."""
    from pathlib import Path

    import hoitg.core.fit.refine as refine_mod
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.reconstructor import Reconstructor
    from hoitg.core.request.request import Request
    from hoitg.service.settings import default_export_dir

    sample = Path(__file__).resolve().parents[1] / "docs" / "sample"
    fields = dict(image=(sample / "photo.jpg").read_bytes(), object="stool",
                  human_mask=(sample / "human_mask.png").read_bytes(),
                  object_mask=(sample / "object_mask.png").read_bytes(), refine="all")
    rec = Reconstructor.open(Bundle.load(default_export_dir()), threads=2)
    try:
        clothed = rec(Request(**fields))
        bare_fits = tuple(f for f in refine_mod.FITS["all"] if f != "clothes")
        monkeypatch.setitem(refine_mod.FITS, "all", bare_fits)
        bare = rec(Request(**fields))
    finally:
        rec.close()
    report = clothed.refine["clothes_stage"]
    assert report["accepted"] and clothed.refine["clothes"] is True
    assert bare.refine["clothes"] is False and "clothes_stage" not in bare.refine
    assert np.array_equal(clothed.rotation, bare.rotation) and np.array_equal(clothed.translation, bare.translation)
    assert np.array_equal(clothed.joints, bare.joints)
    moved = np.linalg.norm(clothed.human_vertices - bare.human_vertices, axis=1)
    assert 0.0 < moved.max() <= CLOTHES_MAX_M + 1e-9  # along the normals, at most the largest garment
    assert clothed.agreement["human_mask_iou"] > bare.agreement["human_mask_iou"]
    assert report["iou"][1] > report["iou"][0]
    assert clothed.agreement["object_mask_iou"] == bare.agreement["object_mask_iou"]
