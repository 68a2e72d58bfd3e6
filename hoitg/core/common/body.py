"""The body model's linear blend skinning in numpy, for the service's pose stage (torch-free).

The same arrays and the same arithmetic as ``hoitg.model.body.lbs.LBSBodyModel`` (a test holds
the two to 1e-5 m): rest vertices and joints linear in the shape coefficients, forward kinematics
over the 52-joint tree, skinning by ``lbs_weights``. What the pose stage needs of it: the global
transform of every joint for a pose, and the change between two poses as per-joint rigid maps,
which deform the network's own mesh (its detail kept) instead of re-posing the template.

Where the arrays come from (:func:`body_for_bundle`): ``body/lbs.npz`` in the bundle (an imported
SMPL-H bundle carries the user's own arrays there; never committed), else, for an Anny bundle,
the Anny data this package ships; either must hash to the manifest's ``body.arrays_sha256``.
"""
from __future__ import annotations

import hashlib
from functools import cached_property
from pathlib import Path

import numpy as np

from hoitg import DATA_DIR
from hoitg.core.common.geometry import rot6d_to_matrix

ARRAYS = ("v_template", "shapedirs", "j_template", "j_shapedirs", "lbs_weights", "keypoint_regressor", "faces",
          "posedirs", "pose_mean")
SHIPPED = {"anny": DATA_DIR / "body" / "anny_lbs.npz"}


class BodyLBS:
    def __init__(self, name: str, arrays: dict, parents):
        self.name = name
        self.arrays = {k: np.asarray(v) for k, v in arrays.items() if v is not None}
        a = self.arrays
        self.v_template = a["v_template"].astype(np.float64)
        self.shapedirs = a["shapedirs"].astype(np.float64)
        self.j_template = a["j_template"].astype(np.float64)
        self.j_shapedirs = a["j_shapedirs"].astype(np.float64)
        self.lbs_weights = a["lbs_weights"].astype(np.float32)
        self.keypoint_regressor = a["keypoint_regressor"].astype(np.float64)
        self.faces = a["faces"].astype(np.int64)
        self.posedirs = a.get("posedirs")
        self.pose_mean = a.get("pose_mean")
        self.parents = [int(p) for p in np.asarray(parents)]
        self._parent_index = np.asarray(self.parents)

    @classmethod
    def from_npz(cls, path, name: str) -> "BodyLBS":
        path = Path(path)
        try:
            d = np.load(path)
            arrays = {k: d[k] for k in d.files}
        except Exception as e:
            raise ValueError(f"body model data {path} is unreadable ({e})") from e
        parents = arrays.pop("parents")
        return cls(name, {k: v for k, v in arrays.items() if k in ARRAYS}, parents)

    def arrays_sha256(self) -> str:
        """The hash the training side records (``body_arrays_sha256``): buffers by sorted name,
        float32 / int64 little-endian, each with its shape."""
        h = hashlib.sha256(self.name.split("-")[0].encode())
        for k in sorted(self.arrays):
            a = self.arrays[k]
            a = a.astype("<i8") if np.issubdtype(a.dtype, np.integer) else a.astype("<f4")
            h.update(k.encode())
            h.update(str(tuple(a.shape)).encode())
            h.update(a.tobytes())
        return h.hexdigest()

    def rest(self, betas: np.ndarray):
        b = np.asarray(betas, np.float64)
        return self.v_template + self.shapedirs @ b, self.j_template + self.j_shapedirs @ b

    @cached_property
    def joint_shapedirs(self) -> np.ndarray:
        """[73, 3, nb]: how each of the 73 joints moves at rest per shape coefficient (skeleton joints
        by the joint regressor, vertex keypoints through the keypoint regressor over the vertices)."""
        v, _, nb = self.shapedirs.shape
        kp = (self.keypoint_regressor @ self.shapedirs.reshape(v, 3 * nb)).reshape(-1, 3, nb)
        return np.concatenate([self.j_shapedirs, kp])

    def global_transforms(self, rot: np.ndarray, j_rest: np.ndarray):
        """Local rotations [..., J, 3, 3] -> (G_rot [..., J, 3, 3], G_t [..., J, 3]): each joint's
        global rotation and posed position (batched over leading axes). Fewer than J rotations:
        the first joints of the tree only (parents come before their children)."""
        g_rot = np.empty_like(rot)
        g_t = np.empty(rot.shape[:-2] + (3,))
        n = rot.shape[-3]
        g_rot[..., 0, :, :] = rot[..., 0, :, :]
        g_t[..., 0, :] = j_rest[..., 0, :]
        # each joint's offset from its parent at rest: j_rest [J, 3], or batched like rot ([..., J, 3]:
        # a shape per pose), as a column for the matrix products
        bone = (j_rest[..., 1:n, :] - j_rest[..., self._parent_index[1:n], :])[..., None]
        for k in range(1, n):
            p = self.parents[k]
            g_rot[..., k, :, :] = g_rot[..., p, :, :] @ rot[..., k, :, :]
            g_t[..., k, :] = g_t[..., p, :] + (g_rot[..., p, :, :] @ bone[..., k - 1, :, :])[..., 0]
        return g_rot, g_t

    def pose_matrices(self, pose6d: np.ndarray) -> np.ndarray:
        rot = rot6d_to_matrix(pose6d)
        if self.pose_mean is not None:
            raise NotImplementedError("a body with a pose mean (SMPL-H's hands) needs the axis-angle path")
        return rot

    def forward(self, betas, rot: np.ndarray, pelvis_relative: bool = True):
        """-> (vertices [V,3], joints [73,3]) of one pose (rot [J,3,3]), as LBSBodyModel.forward."""
        v, j = self.rest(betas)
        if self.posedirs is not None:
            feat = (rot[1:] - np.eye(3)).reshape(-1)
            v = v + (feat @ self.posedirs).reshape(-1, 3)
        g_rot, g_t = self.global_transforms(rot, j)
        a_t = g_t - np.einsum("jab,jb->ja", g_rot, j)
        w_rot = np.einsum("vj,jab->vab", self.lbs_weights, g_rot)
        verts = np.einsum("vab,vb->va", w_rot, v) + self.lbs_weights @ a_t
        joints = np.concatenate([g_t, self.keypoint_regressor @ verts])
        if pelvis_relative:
            verts, joints = verts - g_t[0], joints - g_t[0]
        return verts, joints


def body_for_bundle(bundle) -> tuple[BodyLBS | None, str]:
    """The bundle's body model for the pose stage, or (None, why not)."""
    from hoitg.core.common.joints import SMPLH_PARENTS

    body = bundle.manifest.get("body", {})
    name = body.get("model", "")
    own = Path(bundle.root) / "body" / "lbs.npz"
    path = own if own.is_file() else SHIPPED.get(name)
    if path is None or not Path(path).is_file():
        return None, (f"the bundle's body ({name}) has no skinning data: put its arrays in body/lbs.npz "
                      "(hoitg export writes them for an imported SMPL-H model)")
    try:
        lbs = BodyLBS.from_npz(path, name)
    except ValueError as e:
        return None, str(e)
    if len(lbs.parents) != len(SMPLH_PARENTS) or lbs.pose_mean is not None:
        return None, f"{path}: the pose stage supports 52-joint bodies without a pose mean"
    want = body.get("arrays_sha256")
    if want and lbs.arrays_sha256() != want:
        return None, f"{path} does not match the bundle's body (arrays_sha256 differs)"
    return lbs, ""
