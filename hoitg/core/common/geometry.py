"""Rotation conversions and Procrustes in numpy (the service's side; no torch).

Conventions, shared with ``hoitg.model.network.geometry`` (its torch twin):
- 6D rotation: the six numbers are a 3x2 matrix read row-major; its columns a1, a2
  are Gram-Schmidt orthonormalised into b1, b2 and b3 = b1 x b2; R = [b1 b2 b3].
- Axis-angle: a 3-vector whose direction is the axis and whose norm is the angle (rad).
- Procrustes fits ``target ~= s * R @ source + t`` (points as rows).
"""
from __future__ import annotations

import numpy as np


def rot6d_to_matrix(x: np.ndarray) -> np.ndarray:
    """[..., 6] -> [..., 3, 3]."""
    m = np.asarray(x, dtype=np.float64).reshape(*np.shape(x)[:-1], 3, 2)
    a1, a2 = m[..., 0], m[..., 1]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    b2 = a2 - (b1 * a2).sum(-1, keepdims=True) * b1
    b2 = b2 / np.linalg.norm(b2, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def matrix_to_rot6d(r: np.ndarray) -> np.ndarray:
    """[..., 3, 3] -> [..., 6] (the first two columns, row-major)."""
    r = np.asarray(r)
    return r[..., :, :2].reshape(*r.shape[:-2], 6)


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Rodrigues: [..., 3] -> [..., 3, 3]."""
    aa = np.asarray(aa, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    axis = aa / np.maximum(angle, 1e-12)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*aa.shape[:-1], 3, 3)
    s, c = np.sin(angle)[..., None], np.cos(angle)[..., None]
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + s * k + (1 - c) * (k @ k)


def matrix_to_axis_angle(r: np.ndarray) -> np.ndarray:
    """[..., 3, 3] -> [..., 3], angle in [0, pi]."""
    from scipy.spatial.transform import Rotation

    r = np.asarray(r, dtype=np.float64)
    flat = r.reshape(-1, 3, 3)
    out = Rotation.from_matrix(flat).as_rotvec()
    return out.reshape(*r.shape[:-2], 3)


def procrustes(source: np.ndarray, target: np.ndarray, scale: bool = False):
    """Kabsch (``scale=False``) or Umeyama similarity fit of batched point sets.

    source, target: [..., N, 3]. Returns (s [...], R [..., 3, 3], t [..., 3]) with
    ``target ~= s * source @ R.T + t``; R is a proper rotation (det +1).
    """
    a = np.asarray(source, dtype=np.float64)
    b = np.asarray(target, dtype=np.float64)
    ca, cb = a.mean(-2, keepdims=True), b.mean(-2, keepdims=True)
    a0, b0 = a - ca, b - cb
    cov = np.swapaxes(b0, -1, -2) @ a0 / a.shape[-2]  # [...,3,3]
    u, d, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(u @ vt))
    fix = np.ones(d.shape)
    fix[..., -1] = sign
    rot = u @ (fix[..., :, None] * vt)
    if scale:
        var_a = (a0 ** 2).sum((-1, -2)) / a.shape[-2]
        s = (d * fix).sum(-1) / var_a
    else:
        s = np.ones(a.shape[:-2])
    t = cb[..., 0, :] - s[..., None] * np.einsum("...ij,...j->...i", rot, ca[..., 0, :])
    return s, rot, t


def apply_similarity(points: np.ndarray, s, rot, t) -> np.ndarray:
    """s * points @ R.T + t for batched points [..., N, 3]."""
    s = np.asarray(s)[..., None, None]
    return s * (points @ np.swapaxes(rot, -1, -2)) + np.asarray(t)[..., None, :]


def project_points(points: np.ndarray, focal, principal) -> np.ndarray:
    """Camera-frame points [N, 3] -> pixels [N, 2] (OpenCV pinhole; depths clamped at 1 mm)."""
    p = np.asarray(points, np.float64)
    return p[:, :2] / np.maximum(p[:, 2:3], 1e-3) * np.asarray(focal, np.float64) + np.asarray(principal, np.float64)
