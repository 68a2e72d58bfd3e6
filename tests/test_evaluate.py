"""The paper's metrics on hand-made cases with known answers."""
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from hoitg.model.training.evaluate import aggregate, chamfer_cm, score_one


def grid(n=60, z=0.0):
    xs = np.linspace(0, 1, n)
    x, y = np.meshgrid(xs, xs)
    return np.stack([x.ravel(), y.ravel(), np.full(n * n, z)], 1)


def test_chamfer_of_an_offset_plane_is_twice_the_offset():
    a, b = grid(), grid(z=0.03)  # 3 cm apart, identical xy samples
    assert chamfer_cm(a, b) == pytest.approx(6.0, abs=1e-9)


def meshes():
    human = trimesh.creation.icosphere(3, radius=0.3)
    obj = trimesh.creation.box(extents=(0.4, 0.2, 0.3))
    obj.apply_translation([0.6, 0, 0])
    return human, obj


def test_a_similarity_transformed_copy_scores_zero():
    human, obj = meshes()
    r = Rotation.random(random_state=4).as_matrix()
    move = lambda v: 1.3 * v @ r.T + [0.2, -1.0, 3.0]  # noqa: E731
    res = score_one(move(human.vertices), human.vertices, human.faces, move(obj.vertices), obj.vertices, obj.faces)
    assert res["cd_human_cm"] < 1e-6 and res["cd_object_cm"] < 1e-6


def test_object_error_shows_after_the_joint_alignment():
    human, obj = meshes()
    # the object 10 cm off in the prediction: one Procrustes for both cannot hide it
    res = score_one(human.vertices, human.vertices, human.faces, obj.vertices + [0.1, 0, 0], obj.vertices, obj.faces)
    assert res["cd_object_cm"] > 5 and res["cd_human_cm"] > 0


def test_contact_precision_and_recall_by_hand():
    human, obj = meshes()
    v = human.vertices
    o = obj.vertices - [0.6 - 0.2 - 0.31, 0, 0]  # the box spans x 0.31..0.71: 1 cm from the sphere's pole
    from scipy.spatial import cKDTree

    from hoitg.model.training.evaluate import sample_surface

    pred_c = cKDTree(sample_surface(o, obj.faces, seed=2)).query(v)[0] < 0.05
    gt = pred_c.copy()
    gt[np.nonzero(pred_c)[0][: pred_c.sum() // 2]] = False  # half of the predicted contacts are wrong
    extra = np.nonzero(~pred_c)[0][:3]
    gt[extra] = True  # three contacts missed
    res = score_one(v, v, human.faces, o, o, obj.faces, gt, seed=0, contact_on="surface")
    tp = (pred_c & gt).sum()
    assert res["contact_precision"] == pytest.approx(tp / pred_c.sum())
    assert res["contact_recall"] == pytest.approx(tp / gt.sum())
    assert 0 < res["contact_precision"] < 1 and pred_c.sum() >= 4
    assert (v[pred_c][:, 0] > 0.25).all()  # only the side facing the box is in contact


def test_contacts_to_the_object_vertices_as_the_reference():
    """Four human vertices at known distances from a one-triangle object: 1, 4, 50 and 30 cm from
    the nearest object vertex, but all on or near its edge, which surface sampling sees."""
    o = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.5, 1.0, 0]])
    faces_o = np.array([[0, 1, 2]])
    h = np.array([[-0.01, 0, 0], [1.04, 0, 0], [0.5, 0.0, 0.0], [0.3, 0.0, 0.0]])
    faces_h = np.array([[0, 1, 2], [1, 2, 3]])
    gt = np.array([True, False, True, False])
    res = score_one(h, h, faces_h, o, o, faces_o, gt, seed=0)
    # in contact by vertices: h0 (1 cm), h1 (4 cm); h2 is 50 cm from the nearest vertex, h3 30 cm
    assert res["contact_precision"] == pytest.approx(1 / 2)  # h0 right, h1 wrong
    assert res["contact_recall"] == pytest.approx(1 / 2)  # h0 found, h2 missed
    surf = score_one(h, h, faces_h, o, o, faces_o, gt, seed=0, contact_on="surface")
    assert surf["contact_precision"] == pytest.approx(2 / 4) and surf["contact_recall"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="contact_on"):
        score_one(h, h, faces_h, o, o, faces_o, gt, contact_on="faces")


def test_aggregate_skips_undefined_contacts():
    rows = [{"cd_human_cm": 1, "cd_object_cm": 2, "contact_precision": None, "contact_recall": 0.5},
            {"cd_human_cm": 3, "cd_object_cm": 4, "contact_precision": 1.0, "contact_recall": None}]
    a = aggregate(rows)
    assert a["cd_human_cm"] == 2 and a["contact_precision"] == 1.0 and a["contact_recall"] == 0.5
    assert a["contact_precision_images"] == 1


def test_score_files(tmp_path):
    import subprocess
    import sys
    import json

    human, obj = meshes()
    n = 2
    hv = np.stack([human.vertices] * n)
    ov = np.stack([obj.vertices] * n)
    np.savez(tmp_path / "gt.npz", human_vertices=hv, object_vertices=ov, human_faces=human.faces,
             object_faces=obj.faces, contacts=np.zeros((n, len(human.vertices)), bool))
    np.savez(tmp_path / "pred.npz", human_vertices=hv + 0.5, object_vertices=ov + 0.5)
    out = subprocess.run([sys.executable, "-m", "hoitg.cli", "score", "--pred", str(tmp_path / "pred.npz"),
                          "--gt", str(tmp_path / "gt.npz"), "--json"], capture_output=True, text=True, check=True)
    res = json.loads(out.stdout)
    assert res["n"] == 2 and res["cd_human_cm"] < 1e-6  # a pure translation is aligned away
    assert res["contact_on"] == "vertices"


def test_rotation_error_of_a_known_rotation():
    from hoitg.model.training.evaluate import rotation_error_deg

    r = Rotation.random(random_state=1).as_matrix()
    turn = Rotation.from_rotvec(np.radians(30) * np.array([0.6, 0, 0.8])).as_matrix()
    assert rotation_error_deg(r, turn @ r) == pytest.approx(30, abs=1e-6)
    assert rotation_error_deg(r, r) == pytest.approx(0, abs=1e-5)


def test_adds_splits_into_the_depth_the_offset_and_the_rotation():
    """``adds_parts``: an answer whose offset from the pelvis is off only in depth is exact once its depth is the
    truth's; one off sideways too is exact only with its whole offset the truth's; with a wrong rotation as well, the
    ADD-S left with the true offset is that of the rotation alone (a cube turned 90 degrees about an axis: 0, its
    symmetry; turned 45 degrees: the distance of its corners' turn)."""
    from hoitg.model.training.evaluate import adds_m, adds_parts

    g = np.linspace(-0.1, 0.1, 5)
    cube = np.array([[x, y, z] for x in g for y in g for z in g])  # a 20 cm cube's grid of points
    rel_gt = np.array([0.1, -0.2, -0.4])
    gt = cube + rel_gt
    for err, want in (([0.0, 0.0, 0.07], (0.0, 0.0)), ([0.03, 0.0, 0.07], (None, 0.0))):
        err = np.array(err)
        full, depth, offset = adds_parts(cube, np.eye(3), rel_gt + err, gt, err)
        assert full > 0.02
        assert offset == pytest.approx(0.0, abs=1e-12)
        if want[0] is not None:
            assert depth == pytest.approx(0.0, abs=1e-12)
        else:
            assert depth == pytest.approx(adds_m(cube + rel_gt + [0.03, 0, 0], gt), abs=1e-12) and depth > 0.005
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    r45 = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    r90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    err = np.array([0.05, 0.02, 0.1])
    assert adds_parts(cube, r90, rel_gt + err, gt, err)[2] == pytest.approx(0.0, abs=1e-12)
    assert adds_parts(cube, r45, rel_gt + err, gt, err)[2] == pytest.approx(adds_m(cube @ r45.T + rel_gt, gt), abs=1e-12)
    assert adds_m(cube @ r45.T + rel_gt, gt) > 0.005
