"""Rotations and Procrustes, numpy and torch, against known transforms."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hoitg.core.common import geometry as gnp
from hoitg.model.network import geometry as gt


def known_transform(rng, n=50):
    src = rng.normal(size=(n, 3))
    rot = Rotation.random(random_state=1).as_matrix()
    t = np.array([0.3, -1.2, 2.5])
    return src, rot, t


@pytest.mark.parametrize("scale", [1.0, 1.7])
def test_numpy_procrustes_recovers_known_similarity(rng, scale):
    src, rot, t = known_transform(rng)
    dst = scale * src @ rot.T + t
    s, r, tt = gnp.procrustes(src, dst, scale=scale != 1.0)
    assert np.allclose(r, rot, atol=1e-5) and np.allclose(tt, t, atol=1e-5)
    assert abs(s - scale) < 1e-5
    assert np.linalg.det(r) == pytest.approx(1.0)


@pytest.mark.parametrize("scale", [1.0, 0.6])
def test_torch_procrustes_recovers_known_similarity_without_svd(rng, scale):
    src, rot, t = known_transform(rng)
    dst = scale * src @ rot.T + t
    s, r, tt = gt.procrustes(torch.tensor(src[None]), torch.tensor(dst[None]), scale=True)
    assert np.allclose(r[0].numpy(), rot, atol=1e-5)
    assert np.allclose(tt[0].numpy(), t, atol=1e-5)
    assert abs(float(s[0]) - scale) < 1e-5


def test_torch_procrustes_float32_noisy_matches_numpy(rng):
    src = rng.normal(size=(4, 64, 3))
    rots = Rotation.random(4, random_state=3).as_matrix()
    dst = np.einsum("bij,bnj->bni", rots, src) + rng.normal(0, 0.05, size=src.shape)
    _, r_np, t_np = gnp.procrustes(src, dst)
    _, r_t, t_t = gt.procrustes(torch.tensor(src, dtype=torch.float32), torch.tensor(dst, dtype=torch.float32))
    assert np.abs(r_t.numpy() - r_np).max() < 1e-4
    assert np.abs(t_t.numpy() - t_np).max() < 1e-4


def test_reflection_is_fixed_to_a_proper_rotation(rng):
    src = rng.normal(size=(30, 3))
    mirror = np.diag([1.0, 1.0, -1.0])
    dst = src @ mirror.T
    _, r, _ = gnp.procrustes(src, dst)
    _, r_t, _ = gt.procrustes(torch.tensor(src[None]), torch.tensor(dst[None]))
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert torch.det(r_t[0]).item() == pytest.approx(1.0)
    assert np.allclose(r, r_t[0].numpy(), atol=1e-5)


def test_rotation_conversions_round_trip(rng):
    rots = Rotation.random(20, random_state=2).as_matrix()
    aa = Rotation.from_matrix(rots).as_rotvec()
    assert np.allclose(gnp.axis_angle_to_matrix(aa), rots, atol=1e-10)
    assert np.allclose(gnp.matrix_to_axis_angle(rots), aa, atol=1e-8)
    assert np.allclose(gnp.rot6d_to_matrix(gnp.matrix_to_rot6d(rots)), rots, atol=1e-10)
    r_t = torch.tensor(rots)
    assert torch.allclose(gt.axis_angle_to_matrix(torch.tensor(aa)), r_t, atol=1e-7)
    assert torch.allclose(gt.matrix_to_axis_angle(r_t), torch.tensor(aa), atol=1e-6)
    assert torch.allclose(gt.rot6d_to_matrix(gt.matrix_to_rot6d(r_t)), r_t, atol=1e-10)
    # the torch and numpy 6D conventions agree on an arbitrary (non-orthonormal) input
    x = rng.normal(size=(5, 6))
    assert np.allclose(gt.rot6d_to_matrix(torch.tensor(x)).numpy(), gnp.rot6d_to_matrix(x), atol=1e-10)


def test_axis_angle_near_pi_is_stable():
    aa = np.array([[0, 0, np.pi - 1e-6], [1e-9, 0, 0]])
    r = torch.tensor(gnp.axis_angle_to_matrix(aa))
    back = gt.matrix_to_axis_angle(r).numpy()
    assert np.allclose(gnp.axis_angle_to_matrix(back), r.numpy(), atol=1e-6)


def test_work_grid_distances_match_known_values_and_the_broadcast_forms_to_the_bit(rng):
    """The fits' inner-loop distances (rewritten coordinate by coordinate for speed, session 17): known
    values on a unit square and a ramp, and the same floats as the [N, M, D] broadcast forms they replace
    (the answers must not move by a bit)."""
    from hoitg.core.common.work_grid import dist_to_polygon, pair_sq_dist, sample_bilinear

    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    pts = np.array([[0.5, 0.5], [2.0, 0.5], [-3.0, -4.0], [0.5, 0.0]])
    assert np.allclose(dist_to_polygon(pts, square), [0.5, 1.0, 5.0, 0.0])
    assert np.allclose(pair_sq_dist(pts[:2], square[:2]), [[0.5, 0.5], [4.25, 1.25]])
    ramp = np.tile(np.arange(8.0), (8, 1))  # value = x
    assert np.allclose(sample_bilinear(ramp, np.array([[2.25, 3.5], [10.0, 1.0]])), [2.25, 6.999 + 3.001])
    for n, m, d in ((60, 20, 2), (200, 40, 2), (30, 500, 3)):
        a, b = rng.normal(size=(n, d)) * 50, rng.normal(size=(m, d)) * 50
        assert np.array_equal(pair_sq_dist(a, b), ((a[:, None, :] - b[None]) ** 2).sum(-1))
        if d == 2:
            b[3] = b[2]  # a zero-length edge
            e, f = b, np.roll(b, -1, 0)
            ab = f - e
            t = np.clip(((a[:, None, :] - e[None]) * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)[None], 0, 1)
            ref = np.linalg.norm(a[:, None, :] - (e[None] + t[..., None] * ab[None]), axis=-1).min(1)
            assert np.array_equal(dist_to_polygon(a, b), ref)
    for dtype in (np.float32, np.float64):
        dt = (rng.random((64, 64)) * 30).astype(dtype)
        p = rng.uniform(-10, 74, (500, 2))
        q = np.clip(p, 0, 64 - 1.001)
        x0, y0 = np.floor(q[:, 0]).astype(int), np.floor(q[:, 1]).astype(int)
        fx, fy = q[:, 0] - x0, q[:, 1] - y0
        ref = (dt[y0, x0] * (1 - fx) * (1 - fy) + dt[y0, x0 + 1] * fx * (1 - fy)
               + dt[y0 + 1, x0] * (1 - fx) * fy + dt[y0 + 1, x0 + 1] * fx * fy) + np.linalg.norm(p - q, axis=1)
        assert np.array_equal(sample_bilinear(dt, p), ref)


def _central(f, x, h=1e-6):
    """Central differences of f: R^n -> R^m at x -> [m, n]."""
    cols = []
    for c in range(len(x)):
        e = np.zeros(len(x))
        e[c] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, -1)


def test_the_fits_analytic_gradients_match_central_differences(rng):
    """The gradients the local fits' Jacobians are built from (hoitg.core.common.work_grid), each against central
    differences at random points away from kinks: a bilinear distance map's (inside and beyond the map: the added
    distance), a polygon's outline distance with respect to its vertices, a rigid point's with respect to the
    pose's axis-angle change (SO(3)'s left Jacobian) and translation, and the projection's."""
    from hoitg.core.common.work_grid import (View, dist_to_polygon, dist_to_polygon_grad, left_jacobian,
                                             point_jacobian, rotation_from_vector, sample_bilinear,
                                             sample_bilinear_grad)

    dt = rng.random((20, 20)) * 5
    pts = np.r_[rng.uniform(1, 18, (30, 2)), [[-2.3, 4.6], [25.2, 7.3], [5.4, 30.6]]]
    g = sample_bilinear_grad(dt, pts)
    for k, p in enumerate(pts):
        num = _central(lambda q: sample_bilinear(dt, q[None])[0], p)
        assert np.allclose(g[k], num, atol=1e-5), (p, g[k], num)

    poly = np.array([[0.0, 0.0], [10.0, 1.0], [12.0, 9.0], [2.0, 11.0]])
    q = rng.uniform(-3, 15, (40, 2))
    d, seg, t, u = dist_to_polygon_grad(q, poly)
    assert np.allclose(d, dist_to_polygon(q, poly), atol=1e-12)
    for k in range(len(q)):
        num = _central(lambda v: dist_to_polygon(q[k:k + 1], v.reshape(4, 2))[0], poly.ravel()).reshape(4, 2)
        want = np.zeros((4, 2))
        want[seg[k]] -= (1 - t[k]) * u[k]
        want[(seg[k] + 1) % 4] -= t[k] * u[k]
        assert np.allclose(want, num, atol=1e-5), k

    r0 = rotation_from_vector(np.array([0.4, -1.1, 0.3]))
    t0 = np.array([0.1, -0.2, 2.5])
    tmpl = rng.normal(0, 0.3, (5, 3))
    x = np.array([0.2, -0.1, 0.3, 0.02, -0.01, 0.05])

    def place(xx):
        return tmpl @ (rotation_from_vector(xx[:3]) @ r0).T + t0 + xx[3:]

    p3 = place(x)
    jp = point_jacobian(p3, t0 + x[3:], left_jacobian(x[:3]))
    assert np.allclose(jp, _central(lambda xx: place(xx), x), atol=1e-6)
    view = View(0.0, 0.0, 1.0, 600.0, 610.0, 64.0, 60.0, 128)
    assert np.allclose(view.project_jacobian(p3), _central(lambda pp: view.project(pp.reshape(5, 3)), p3.ravel())
                       .reshape(5, 2, 5, 3)[np.arange(5), :, np.arange(5)], atol=1e-5)


def test_sample_points_are_spread_along_their_order_and_follow_a_change_by_little():
    """``spread`` keeps the ends and evenly spaced items between; ``contour_points`` spread along a disc's
    outline: the same disc gives the same points, and one pixel more on the outline moves every chosen point by
    at most a couple of pixels (a random choice drew another set: the fits' samples followed float noise)."""
    from hoitg.core.common.work_grid import contour_points, spread

    assert spread(np.arange(10), 20).tolist() == list(range(10))
    assert spread(np.arange(101), 5).tolist() == [0, 25, 50, 75, 100]
    yy, xx = np.mgrid[:200, :200]
    disc = (xx - 100) ** 2 + (yy - 100) ** 2 < 70 ** 2
    a = contour_points(disc, 100)
    assert len(a) == 100 and np.array_equal(a, contour_points(disc.copy(), 100))
    assert np.all(np.abs(np.hypot(a[:, 0] - 100, a[:, 1] - 100) - 70) < 1.5)  # on the outline
    gaps = np.linalg.norm(np.diff(a, axis=0), axis=1)
    assert gaps.max() < 2.5 * np.median(gaps)  # spread along it, no clumps
    bumped = disc.copy()
    bumped[100, 170] = True  # one pixel more on the outline
    b = contour_points(bumped, 100)
    from scipy.spatial import cKDTree

    assert cKDTree(a).query(b)[0].max() < 3.0


def test_the_depth_behind_a_paired_vertex_and_its_derivative():
    """``work_grid.depth_behind``: a point 2 cm behind its vertex's tangent plane is 2 cm deep (1.5 cm beyond a 5 mm
    offset), one in front or unpaired is not; ``depth_behind_jacobian`` is its derivative under a rigid motion."""
    from hoitg.core.common.work_grid import (depth_behind, depth_behind_jacobian, left_jacobian, point_jacobian,
                                             rotation_from_vector)

    verts = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0]])
    normals = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])  # facing the camera
    p3 = np.array([[0.01, 0.0, 1.02], [0.3, 0.01, 0.99], [0.0, 0.0, 1.05]])
    hit, qi = np.array([True, True, False]), np.array([0, 1, 0])
    assert depth_behind(p3, hit, qi, verts, normals) == pytest.approx([0.02, 0.0, 0.0])
    assert depth_behind(p3, hit, qi, verts, normals, 0.005) == pytest.approx([0.015, 0.0, 0.0])
    # a rigid motion x (rotation vector, translation) of the points about t: central differences
    t, x0 = np.array([0.1, 0.0, 1.0]), np.array([0.01, -0.02, 0.03, 0.001, 0.002, 0.003])

    def moved(x):
        return (p3 - t) @ rotation_from_vector(x[:3]).T + t + x[3:]

    p = moved(x0)
    dp = point_jacobian(p, t + x0[3:], left_jacobian(x0[:3]))
    jac = depth_behind_jacobian(depth_behind(p, hit, qi, verts, normals), qi, normals, dp)
    eps, num = 1e-6, np.zeros((3, 6))
    for c in range(6):
        e = np.eye(6)[c] * eps
        num[:, c] = (depth_behind(moved(x0 + e), hit, qi, verts, normals) -
                     depth_behind(moved(x0 - e), hit, qi, verts, normals)) / (2 * eps)
    assert np.allclose(jac, num, atol=1e-6)
    assert np.abs(jac[0]).max() > 0.1 and not jac[1:].any()  # only the sunk point moves its depth
