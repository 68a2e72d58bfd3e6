"""Body models: LBS values, frames, SMPL-H through smplx on made-up files."""
import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hoitg import DATA_DIR
from hoitg.model.body import load_body_model
from hoitg.model.body.joints import JOINT_NAMES, SMPLH_JOINT_NAMES
from hoitg.model.network.geometry import matrix_to_rot6d


def identity_pose(b=1):
    return torch.eye(3).expand(b, 52, 3, 3)


def test_zero_pose_mean_shape_is_the_template(anny):
    out = anny(torch.zeros(1, 10), identity_pose(), pelvis_relative=False)
    assert torch.allclose(out["vertices"][0], anny.v_template, atol=1e-6)
    assert torch.allclose(out["joints"][0, :52], anny.j_template, atol=1e-6)
    assert out["joints"].shape == (1, 73, 3)


def test_pose_formats_agree(anny):
    rots = torch.tensor(Rotation.random(52, random_state=0).as_rotvec() * 0.3, dtype=torch.float32)[None]
    from hoitg.model.network.geometry import axis_angle_to_matrix

    mats = axis_angle_to_matrix(rots)
    betas = torch.randn(1, 10)
    a = anny(betas, rots)["vertices"]
    b = anny(betas, mats)["vertices"]
    c = anny(betas, matrix_to_rot6d(mats))["vertices"]
    assert torch.allclose(a, b, atol=1e-5) and torch.allclose(a, c, atol=1e-5)


def test_root_rotation_rotates_the_pelvis_relative_body(anny):
    r = torch.tensor(Rotation.from_euler("y", 90, degrees=True).as_matrix(), dtype=torch.float32)
    pose = identity_pose().clone()
    pose[:, 0] = r
    base = anny(torch.zeros(1, 10), identity_pose())["vertices"][0]
    turned = anny(torch.zeros(1, 10), pose)["vertices"][0]
    assert torch.allclose(turned, base @ r.T, atol=1e-5)


def test_anny_is_upright_and_faces_the_camera(anny):
    j = anny(torch.zeros(1, 10), identity_pose())["joints"][0]
    name = JOINT_NAMES.index
    assert j[name("head"), 1] < -0.4  # y down: the head is above the pelvis
    assert j[name("left_ankle"), 1] > 0.7
    assert j[name("nose"), 2] < j[name("head"), 2]  # z forward: the face points at the camera
    assert j[name("left_hip"), 0] > 0 > j[name("right_hip"), 0]  # facing us, the body's left is image right
    height = anny.v_template[:, 1].max() - anny.v_template[:, 1].min()
    assert 1.4 < float(height) < 2.0


def test_knee_bend_moves_only_the_leg(anny):
    pose = identity_pose().clone()
    k = SMPLH_JOINT_NAMES.index("left_knee")
    pose[:, k] = torch.tensor(Rotation.from_euler("x", 60, degrees=True).as_matrix(), dtype=torch.float32)
    a = anny(torch.zeros(1, 10), identity_pose())["vertices"][0]
    b = anny(torch.zeros(1, 10), pose)["vertices"][0]
    moved = (b - a).norm(dim=-1) > 1e-4
    ankle = anny.j_template[SMPLH_JOINT_NAMES.index("left_ankle")]
    assert moved.sum() > 100
    # what moved lies below the hip (skin blends into the thigh) on the left side; the head did not move
    assert (a[moved][:, 1] > anny.j_template[SMPLH_JOINT_NAMES.index("left_hip"), 1]).all()
    assert (a[moved][:, 0] > 0).float().mean() > 0.95
    assert (b - a)[:, 1][a[:, 1] < -0.5].abs().max() < 1e-6
    assert ankle[1] > anny.j_template[k, 1]


def test_shipped_anny_report_is_what_the_docs_claim():
    rep = json.loads((DATA_DIR / "body" / "anny_lbs.json").read_text())
    assert rep["vertices"] == 13718 and rep["shape_coefficients"] == 10
    assert rep["posed_mean_vertex_error_mm"] < 2.5
    doc = (DATA_DIR.parent.parent / "docs" / "BODY_MODELS.md").read_text()
    assert f"{rep['posed_mean_vertex_error_mm']:.2f} mm" in doc


def test_smplh_structure_only_has_smplh_dimensions():
    body = load_body_model("smplh")
    assert body.num_vertices == 6890 and body.num_betas == 10 and len(body.kinematic_tree) == 52
    out = body(torch.zeros(2, 10), torch.zeros(2, 52, 3))
    assert out["vertices"].shape == (2, 6890, 3) and out["joints"].shape == (2, 73, 3)


def make_fake_smplh(folder, rng):
    """A made-up SMPLH_NEUTRAL.npz with SMPL-H's array names and shapes (never real data)."""
    from hoitg.model.body.joints import SMPLH_PARENTS
    from hoitg.model.body.lbs import uv_sphere

    v, f = uv_sphere(6890)
    w = rng.random((6890, 52)) ** 6
    w /= w.sum(1, keepdims=True)
    jreg = rng.random((52, 6890)) * (rng.random((52, 6890)) > 0.995)
    jreg /= jreg.sum(1, keepdims=True)
    kintree = np.array([[4294967295] + SMPLH_PARENTS[1:], list(range(52))], dtype=np.int64)
    arrays = dict(
        v_template=v, f=f.astype(np.int64), J_regressor=jreg, kintree_table=kintree, weights=w,
        posedirs=rng.normal(0, 1e-3, (6890, 3, 51 * 9)), shapedirs=rng.normal(0, 1e-2, (6890, 3, 16)),
        hands_componentsl=rng.normal(size=(45, 45)), hands_componentsr=rng.normal(size=(45, 45)),
        hands_meanl=rng.normal(0, 0.2, 45), hands_meanr=rng.normal(0, 0.2, 45),
    )
    folder.mkdir(parents=True, exist_ok=True)
    np.savez(folder / "SMPLH_NEUTRAL.npz", **arrays)
    return folder


def test_smplh_from_user_folder_matches_smplx(tmp_path, rng):
    """Our LBS on SMPL-H arrays read through smplx equals smplx's own forward (73 joints)."""
    smplx = pytest.importorskip("smplx")
    folder = make_fake_smplh(tmp_path / "smplh", rng)
    body = load_body_model("smplh", tmp_path)
    ref = smplx.create(str(tmp_path), model_type="smplh", gender="neutral", num_betas=10, use_pca=False,
                       flat_hand_mean=False, ext="npz")
    aa = torch.tensor(rng.normal(0, 0.3, (2, 52, 3)), dtype=torch.float32)
    betas = torch.tensor(rng.normal(size=(2, 10)), dtype=torch.float32)
    with torch.no_grad():
        r = ref(betas=betas, global_orient=aa[:, 0], body_pose=aa[:, 1:22].reshape(2, -1),
                left_hand_pose=aa[:, 22:37].reshape(2, -1), right_hand_pose=aa[:, 37:].reshape(2, -1))
        ours = body(betas, aa, pelvis_relative=False)
    assert r.joints.shape[1] == 73
    assert torch.allclose(ours["vertices"], r.vertices, atol=1e-5)
    assert torch.allclose(ours["joints"], r.joints, atol=1e-5)
    assert folder.exists()


def test_missing_smplh_folder_says_what_to_do(tmp_path):
    with pytest.raises(FileNotFoundError, match="SMPLH_NEUTRAL"):
        load_body_model("smplh", tmp_path)
