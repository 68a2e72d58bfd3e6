"""Linear blend skinning body model: one interface for Anny and SMPL-H.

A body model holds fixed arrays as buffers and its ``forward`` is LBS in one
function (as smplx's ``lbs``). Frames and units: metres; Anny's data is stored in
the camera frame (OpenCV: x right, y down, z forward; zero pose = standing, facing
the camera); SMPL-H keeps smplx's native frame (y up, facing +z), so that the
official checkpoint's root rotations stay valid: the root rotation maps it into the
camera. See docs/CONVENTIONS.md.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hoitg.model.body.joints import NUM_BODY_JOINTS
from hoitg.model.network.geometry import axis_angle_to_matrix, matrix_to_axis_angle, rot6d_to_matrix


class LBSBodyModel(nn.Module):
    """Buffers (V vertices, J=52 joints, K=21 keypoints, S=10 shape coefficients):

    - v_template [V,3], shapedirs [V,3,S]: rest vertices = v_template + shapedirs @ betas
    - j_template [J,3], j_shapedirs [J,3,S]: rest joints, linear in betas too
    - parents [J] (int64, -1 for the root), lbs_weights [V,J]
    - keypoint_regressor [K,V]: keypoints = regressor @ posed vertices
    - faces [F,3] (int64)
    - posedirs [(J-1)*9, V*3] (optional, SMPL's pose correctives)
    - pose_mean [J,3] (optional, axis-angle added to the pose: SMPL-H's hand mean)
    """

    def __init__(self, name: str, v_template, shapedirs, j_template, j_shapedirs, parents,
                 lbs_weights, keypoint_regressor, faces, posedirs=None, pose_mean=None):
        super().__init__()
        self.name = name
        f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
        self.register_buffer("v_template", f32(v_template))
        self.register_buffer("shapedirs", f32(shapedirs))
        self.register_buffer("j_template", f32(j_template))
        self.register_buffer("j_shapedirs", f32(j_shapedirs))
        self.register_buffer("lbs_weights", f32(lbs_weights))
        self.register_buffer("keypoint_regressor", f32(keypoint_regressor))
        self.register_buffer("faces", torch.as_tensor(np.asarray(faces), dtype=torch.int64))
        self.register_buffer("posedirs", None if posedirs is None else f32(posedirs))
        self.register_buffer("pose_mean", None if pose_mean is None else f32(pose_mean))
        self.parents = [int(p) for p in np.asarray(parents)]
        assert len(self.parents) == NUM_BODY_JOINTS

    # ------------------------------------------------------------------ info
    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[-1]

    @property
    def kinematic_tree(self) -> list[int]:
        return list(self.parents)

    @classmethod
    def from_npz(cls, path: str | Path, name: str) -> "LBSBodyModel":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"body model data {path} not found")
        try:
            d = np.load(path)
            arrays = {k: d[k] for k in d.files}
        except Exception as e:  # truncated / not an npz
            raise ValueError(f"body model data {path} is unreadable ({e}); rebuild it") from e
        return cls(name, **arrays)

    # ------------------------------------------------------------------ forward
    def pose_to_matrix(self, pose: torch.Tensor) -> torch.Tensor:
        """pose [B,J,6] (6D), [B,J,3] (axis-angle) or [B,J,3,3] -> [B,J,3,3], pose_mean applied."""
        if pose.shape[-1] == 6:
            rot = rot6d_to_matrix(pose)
            if self.pose_mean is None:
                return rot
            pose = matrix_to_axis_angle(rot)
        elif pose.shape[-2:] == (3, 3):
            if self.pose_mean is None:
                return pose
            pose = matrix_to_axis_angle(pose)
        if self.pose_mean is not None:
            pose = pose + self.pose_mean
        return axis_angle_to_matrix(pose)

    def forward(self, betas: torch.Tensor, pose: torch.Tensor, pelvis_relative: bool = True) -> dict:
        """betas [B,S], pose [B,52,6|3|3x3] -> vertices [B,V,3], joints [B,73,3] (m).

        With ``pelvis_relative`` (the paper's convention) both are minus joint 0.
        """
        rot = self.pose_to_matrix(pose)
        b = rot.shape[0]
        betas = betas.to(self.v_template.dtype)
        v = self.v_template + torch.einsum("vcs,bs->bvc", self.shapedirs, betas)
        j = self.j_template + torch.einsum("jcs,bs->bjc", self.j_shapedirs, betas)
        if self.posedirs is not None:
            eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
            feat = (rot[:, 1:] - eye).reshape(b, -1)
            v = v + (feat @ self.posedirs).reshape(b, -1, 3)
        # forward kinematics: G_j = G_parent [R_j | J_j - J_parent]
        g_rot, g_t = [rot[:, 0]], [j[:, 0]]
        for k in range(1, len(self.parents)):
            p = self.parents[k]
            g_rot.append(g_rot[p] @ rot[:, k])
            g_t.append(g_t[p] + (g_rot[p] @ (j[:, k] - j[:, p])[..., None])[..., 0])
        g_rot = torch.stack(g_rot, 1)  # [B,J,3,3]
        g_t = torch.stack(g_t, 1)  # [B,J,3] posed joints
        # skinning transform of joint k: x -> G_rot x + (G_t - G_rot J_k)
        a_t = g_t - (g_rot @ j[..., None])[..., 0]
        w_rot = torch.einsum("vj,bjcd->bvcd", self.lbs_weights, g_rot)
        w_t = torch.einsum("vj,bjc->bvc", self.lbs_weights, a_t)
        verts = (w_rot @ v[..., None])[..., 0] + w_t
        keypoints = torch.einsum("kv,bvc->bkc", self.keypoint_regressor, verts)
        joints = torch.cat([g_t, keypoints], 1)
        if pelvis_relative:
            root = g_t[:, :1]
            verts, joints = verts - root, joints - root
        return {"vertices": verts, "joints": joints}


# ---------------------------------------------------------------------- factories


def _anny_path() -> Path:
    from hoitg import DATA_DIR

    return DATA_DIR / "body" / "anny_lbs.npz"


def uv_sphere(n_vertices: int, radius: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A closed UV sphere with exactly ``n_vertices`` (= 2 + rings * segments) vertices."""
    best = None
    for rings in range(2, n_vertices):
        if (n_vertices - 2) % rings == 0:
            seg = (n_vertices - 2) // rings
            if seg >= 3 and (best is None or abs(seg - 2 * rings) < abs(best[1] - 2 * best[0])):
                best = (rings, seg)
    rings, seg = best
    th = np.linspace(0, np.pi, rings + 2)[1:-1]
    ph = np.linspace(0, 2 * np.pi, seg, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    body = np.stack([np.sin(t) * np.cos(p), np.cos(t), np.sin(t) * np.sin(p)], -1).reshape(-1, 3)
    verts = np.concatenate([[[0, 1, 0]], body, [[0, -1, 0]]]) * radius
    faces = []
    idx = lambda r, s: 1 + r * seg + (s % seg)  # noqa: E731
    for s in range(seg):
        faces.append([0, idx(0, s + 1), idx(0, s)])
        faces.append([n_vertices - 1, idx(rings - 1, s), idx(rings - 1, s + 1)])
    for r in range(rings - 1):
        for s in range(seg):
            faces.append([idx(r, s), idx(r, s + 1), idx(r + 1, s)])
            faces.append([idx(r, s + 1), idx(r + 1, s + 1), idx(r + 1, s)])
    return verts, np.asarray(faces, dtype=np.int64)


def smplh_structure_only(seed: int = 0) -> LBSBodyModel:
    """SMPL-H's dimensions (6890 vertices, 52 joints, 10 betas) with made-up arrays.

    For tests, parameter counts and export dry runs without the licensed model files.
    """
    from hoitg.model.body.joints import SMPLH_PARENTS

    rng = np.random.default_rng(seed)
    v, f = uv_sphere(6890)
    w = rng.random((6890, 52)) ** 8
    w /= w.sum(1, keepdims=True)
    kp = np.zeros((21, 6890))
    kp[np.arange(21), rng.choice(6890, 21, replace=False)] = 1
    j = rng.normal(0, 0.2, (52, 3))
    return LBSBodyModel(
        "smplh-structure", v, rng.normal(0, 0.01, (6890, 3, 10)), j, rng.normal(0, 0.01, (52, 3, 10)),
        SMPLH_PARENTS, w, kp, f, posedirs=rng.normal(0, 1e-3, (51 * 9, 6890 * 3)),
        pose_mean=rng.normal(0, 0.1, (52, 3)) * (np.arange(52) >= 22)[:, None],
    )


def smplh_from_dir(model_dir: str | Path) -> LBSBodyModel:
    """SMPL-H (neutral, 10 betas, full hand pose, hand mean added) read through smplx."""
    import smplx

    from hoitg.model.body.joints import SMPLH_PARENTS

    model_dir = Path(model_dir)
    cands = [model_dir, model_dir / "smplh", model_dir / "SMPLH"]
    found = None
    for d in cands:
        for ext in ("pkl", "npz"):
            if (d / f"SMPLH_NEUTRAL.{ext}").is_file():
                found = (d, ext)
                break
        if found:
            break
    if not found:
        raise FileNotFoundError(
            f"no SMPLH_NEUTRAL.pkl or .npz under {model_dir} (looked in {', '.join(map(str, cands))}); "
            "download SMPL-H from its website and pass the folder that holds it")
    d, ext = found
    m = smplx.create(str(d.parent if d.name.lower() == "smplh" else d), model_type="smplh",
                     gender="neutral", num_betas=10, use_pca=False, flat_hand_mean=False, ext=ext)
    parents = m.parents.numpy().copy()
    parents[0] = -1
    assert list(parents) == SMPLH_PARENTS, "unexpected SMPL-H kinematic tree"
    jreg = m.J_regressor.numpy()
    kp_idx = m.vertex_joint_selector.extra_joints_idxs.numpy()
    kp = np.zeros((len(kp_idx), m.v_template.shape[0]))
    kp[np.arange(len(kp_idx)), kp_idx] = 1
    shapedirs = m.shapedirs.numpy()
    return LBSBodyModel(
        "smplh", m.v_template.numpy(), shapedirs, jreg @ m.v_template.numpy(),
        np.einsum("jv,vcs->jcs", jreg, shapedirs), parents, m.lbs_weights.numpy(), kp,
        m.faces_tensor.numpy(), posedirs=m.posedirs.numpy(), pose_mean=m.pose_mean.numpy().reshape(52, 3),
    )


def body_arrays_sha256(body: LBSBodyModel) -> str:
    """SHA-256 of a body model's arrays (every buffer, by name, as little-endian float32/int64).

    What a checkpoint and a bundle record, so that weights trained on one body's arrays are never
    run, exported or evaluated with another's (e.g. SMPL-H's structure-only stand-in)."""
    h = hashlib.sha256(body.name.split("-")[0].encode())
    for k, v in sorted(body.state_dict().items()):
        if v is None:
            continue
        a = v.detach().cpu().contiguous().numpy()
        h.update(k.encode())
        h.update(str(a.shape).encode())
        h.update(a.astype(a.dtype.newbyteorder("<")).tobytes())
    return h.hexdigest()


def load_body_model(name: str, smplh_dir: str | Path | None = None, real: bool = False) -> LBSBodyModel:
    """'anny' (shipped), 'smplh' (from ``smplh_dir``, or structure-only without it).

    ``real``: the caller trains or evaluates with the body (its arrays become ground truth or the
    network's output), so SMPL-H's structure-only stand-in is refused with what to pass."""
    if name == "anny":
        return LBSBodyModel.from_npz(_anny_path(), name="anny")
    if name == "smplh":
        if not smplh_dir and real:
            raise ValueError(
                "--body smplh needs the SMPL-H model files: pass --smplh-dir DIR, the folder holding "
                "SMPLH_NEUTRAL.pkl or .npz (from SMPL-H's website). Without it SMPL-H is a structure-only "
                "stand-in with made-up arrays, for parameter counts and tests only")
        return smplh_from_dir(smplh_dir) if smplh_dir else smplh_structure_only()
    raise ValueError(f"unknown body model {name!r}: choose 'anny' or 'smplh'")
