"""Rotation conversions and Procrustes in torch (the network's side).

Same conventions as ``hoitg.core.common.geometry`` (the numpy twin used by the service).
Everything here exports to ONNX: the Procrustes avoids SVD (not an ONNX op) by
Horn's quaternion method, whose 4x4 eigenproblem is solved by repeated squaring
(power iteration with 2^k steps); the result is always a proper rotation, the same
as the reflection-fixed Umeyama/Kabsch solution.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """[..., 6] -> [..., 3, 3]: 3x2 read row-major, Gram-Schmidt on its columns."""
    m = x.reshape(*x.shape[:-1], 3, 2)
    a1, a2 = m[..., 0], m[..., 1]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(r: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> [..., 6]."""
    return r[..., :, :2].reshape(*r.shape[:-2], 6)


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues, [..., 3] -> [..., 3, 3]; smooth at zero (as smplx's, eps inside the norm)."""
    angle = torch.sqrt((aa * aa).sum(-1, keepdim=True) + 1e-16)
    axis = aa / angle
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*aa.shape[:-1], 3, 3)
    s, c = torch.sin(angle)[..., None], torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device)
    return eye + s * k + (1 - c) * (k @ k)


def matrix_to_axis_angle(r: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> [..., 3] through the unit quaternion (stable near 0 and pi)."""
    q = matrix_to_quaternion(r)
    w, v = q[..., :1], q[..., 1:]
    # choose the hemisphere with w >= 0 so the angle is in [0, pi]
    sign = torch.where(w < 0, -torch.ones_like(w), torch.ones_like(w))
    w, v = w * sign, v * sign
    n = torch.sqrt((v * v).sum(-1, keepdim=True) + 1e-20)
    angle = 2 * torch.atan2(n, w)
    return v / n * angle


def matrix_to_quaternion(r: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> [..., 4] (w, x, y, z), by the largest-diagonal branch."""
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    cands = torch.stack([
        torch.stack([1 + m00 + m11 + m22, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
        torch.stack([r[..., 2, 1] - r[..., 1, 2], 1 + m00 - m11 - m22, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
        torch.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0], 1 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1]], -1),
        torch.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], 1 - m00 - m11 + m22], -1),
    ], -2)  # [...,4,4]; row i is 4*q_i*q scaled, best when q_i is the largest
    diag = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = diag.argmax(-1, keepdim=True)
    row = torch.gather(cands, -2, best[..., None].expand(*best.shape, 4)).squeeze(-2)
    return F.normalize(row, dim=-1)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """[..., 4] (w, x, y, z), not necessarily unit -> [..., 3, 3]."""
    q = F.normalize(q, dim=-1)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(*q.shape[:-1], 3, 3)


def procrustes(source: torch.Tensor, target: torch.Tensor, scale: bool = False, squarings: int = 24):
    """Batched Kabsch / Umeyama: ``target ~= s * source @ R.T + t``.

    source, target: [B, N, 3]. Returns s [B], R [B, 3, 3] (det +1), t [B, 3].
    """
    ca, cb = source.mean(-2, keepdim=True), target.mean(-2, keepdim=True)
    a, b = source - ca, target - cb
    s_ = a.transpose(-1, -2) @ b  # S[x, y] = sum a_x b_y
    sxx, sxy, sxz = s_[..., 0, 0], s_[..., 0, 1], s_[..., 0, 2]
    syx, syy, syz = s_[..., 1, 0], s_[..., 1, 1], s_[..., 1, 2]
    szx, szy, szz = s_[..., 2, 0], s_[..., 2, 1], s_[..., 2, 2]
    n = torch.stack([
        sxx + syy + szz, syz - szy, szx - sxz, sxy - syx,
        syz - szy, sxx - syy - szz, sxy + syx, szx + sxz,
        szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy,
        sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz,
    ], -1).reshape(*s_.shape[:-2], 4, 4)
    # Shift so every eigenvalue is >= 0 (|lambda| <= nuclear norm <= 2 * sum|S|), then
    # square: M^(2^k) -> lambda_max^(2^k) q q^T. Normalising each step avoids overflow.
    shift = 2 * s_.abs().sum((-1, -2)) + 1e-12
    m = n + shift[..., None, None] * torch.eye(4, dtype=n.dtype, device=n.device)
    for _ in range(squarings):
        m = m / m.abs().amax((-1, -2), keepdim=True)
        m = m @ m
    best = torch.diagonal(m, dim1=-2, dim2=-1).argmax(-1)
    q = torch.gather(m, -1, best[..., None, None].expand(*best.shape, 4, 1)).squeeze(-1)
    rot = quaternion_to_matrix(q)
    if scale:
        var_a = (a * a).sum((-1, -2))
        s = (rot.transpose(-1, -2) * s_).sum((-1, -2)) / var_a  # tr(R S^T)... = sum R_ij S_ji
    else:
        s = torch.ones(source.shape[:-2], dtype=source.dtype, device=source.device)
    t = cb[..., 0, :] - s[..., None] * (rot @ ca[..., 0, :, None])[..., 0]
    return s, rot, t
