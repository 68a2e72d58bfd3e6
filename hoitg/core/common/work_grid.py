"""The work grid and the geometry every fit shares (torch-free): the grid over the crop box on which
silhouettes are drawn and compared (``View``), rasterised silhouettes and their IoU, distance
transforms and their bilinear samples, surface samples and normals of a mesh, small rotation
helpers, and the boxes of photo masks. ``refine``, ``object_search``, ``pose``, ``scoring``,
``instances`` and ``preprocess`` build on it; it imports none of them."""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

WORK_PX = 192


@dataclass
class View:
    """The work grid over the crop box: photo px -> work px ``w = (u - x0) * k``; the answer's camera."""

    x0: float
    y0: float
    k: float
    fx: float
    fy: float
    cx: float
    cy: float
    size: int = WORK_PX

    @classmethod
    def from_answer(cls, crop_box, focal, principal, size: int = WORK_PX) -> "View":
        x0, y0, side = (float(v) for v in crop_box)
        k = size / side
        return cls(x0, y0, k, focal[0] * k, focal[1] * k, (principal[0] - x0) * k, (principal[1] - y0) * k, size)

    def project(self, p: np.ndarray) -> np.ndarray:
        """Camera-frame points [..., 3] -> work px [..., 2]."""
        z = np.maximum(p[..., 2:3], 1e-3)
        return p[..., :2] / z * np.array([self.fx, self.fy]) + np.array([self.cx, self.cy])

    def project_jacobian(self, p: np.ndarray) -> np.ndarray:
        """d project / d p [N, 2, 3] at camera-frame points p [N, 3]."""
        return pinhole_jacobian(p, self.fx, self.fy)

    def ray(self, u: np.ndarray) -> np.ndarray:
        """The viewing ray (z = 1) through work pixel u."""
        return np.array([(u[0] - self.cx) / self.fx, (u[1] - self.cy) / self.fy, 1.0])

    def to_work(self, mask: np.ndarray | None) -> np.ndarray | None:
        """A photo-sized bool mask -> the work grid (area-averaged, > 0.5); only the crop box's part
        of the photo is read."""
        if mask is None:
            return None
        h, w = mask.shape[:2]
        side = self.size / self.k
        x0, y0 = max(0, int(np.floor(self.x0))), max(0, int(np.floor(self.y0)))
        x1, y1 = min(w, int(np.ceil(self.x0 + side)) + 1), min(h, int(np.ceil(self.y0 + side)) + 1)
        if x1 <= x0 or y1 <= y0:
            return np.zeros((self.size, self.size), bool)
        src = mask[y0:y1, x0:x1].astype(np.uint8) * 255
        a = np.array([[self.k, 0, (x0 - self.x0) * self.k], [0, self.k, (y0 - self.y0) * self.k]], np.float32)
        if self.k < 0.5:  # shrink first, so that the warp does not skip pixels
            s = max(self.k * 2, 1e-3)
            src = cv2.resize(src, (max(1, round(src.shape[1] * s)), max(1, round(src.shape[0] * s))),
                             interpolation=cv2.INTER_AREA)
            a[0, 0] = self.k * (x1 - x0) / src.shape[1]
            a[1, 1] = self.k * (y1 - y0) / src.shape[0]
        return cv2.warpAffine(src, a, (self.size, self.size), flags=cv2.INTER_LINEAR) > 127

    def valid(self, image_hw) -> np.ndarray:
        """Work pixels that lie inside the photo."""
        h, w = image_hw
        ys, xs = np.mgrid[0:self.size, 0:self.size]
        u, v = xs / self.k + self.x0, ys / self.k + self.y0
        return (u >= 0) & (u < w) & (v >= 0) & (v < h)


def pinhole_jacobian(p: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """d (x / z * fx + cx, y / z * fy + cy) / d p [N, 2, 3] at camera-frame points p [N, 3] (depths clamped at 1 mm,
    as the projections clamp them)."""
    z = np.maximum(p[:, 2], 1e-3)
    out = np.zeros((len(p), 2, 3))
    out[:, 0, 0], out[:, 1, 1] = fx / z, fy / z
    out[:, 0, 2], out[:, 1, 2] = -fx * p[:, 0] / z ** 2, -fy * p[:, 1] / z ** 2
    return out


def silhouette(verts: np.ndarray, faces: np.ndarray, view: View) -> np.ndarray:
    """Bool [size, size]: the mesh's projection (front-facing triangles in front of the camera).

    A dense mesh (the body: 27k triangles) whose projected triangles are under 1.5 px is splatted
    (its vertices and triangle centres, then a 3x3 closing: the same outline to a pixel, ~15x
    faster than filling every triangle); a coarse one (an object) is filled triangle by triangle."""
    out = np.zeros((view.size, view.size), np.uint8)
    if len(faces) > 4000 and verts[:, 2].min() > 0.05:
        uv = view.project(verts)
        sub = faces[::16]
        if np.median(np.linalg.norm(uv[sub[:, 0]] - uv[sub[:, 1]], axis=1)) < 1.5:
            # back-facing points project inside the outline anyway: no culling needed
            pts = np.concatenate([uv, (uv[faces[:, 0]] + uv[faces[:, 1]] + uv[faces[:, 2]]) / 3])
            ij = np.round(pts).astype(np.int32)
            ok = (ij[:, 0] >= 0) & (ij[:, 0] < view.size) & (ij[:, 1] >= 0) & (ij[:, 1] < view.size)
            out[ij[ok, 1], ij[ok, 0]] = 1
            return cv2.morphologyEx(out, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool)
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    keep = ((n * tri.mean(1)).sum(1) < 0) & (tri[:, :, 2].min(1) > 0.05)
    if not keep.any():
        return out.astype(bool)
    uv = view.project(verts)
    pts = np.round(uv[faces[keep]] * 4).astype(np.int32)
    lim = 4 * view.size * 8
    pts = np.clip(pts, -lim, lim)
    fill = cv2.fillConvexPoly  # positional arguments over a list of rows: the same pixels, the loop ~15% faster
    for t in list(pts):
        fill(out, t, 1, cv2.LINE_8, 2)
    return out.astype(bool)


def masked_iou(sil: np.ndarray, mask: np.ndarray, ignore: np.ndarray | None, valid: np.ndarray) -> float | None:
    region = valid if ignore is None else valid & ~ignore
    union = ((sil | mask) & region).sum()
    return float(((sil & mask) & region).sum() / union) if union else None


def spread(items: np.ndarray, max_n: int) -> np.ndarray:
    """At most ``max_n`` of ``items`` (along the first axis), evenly spaced in their order. Deterministic, and
    one item more or fewer moves the choice by a fraction of its spacing, where a random subset would be
    another draw: a fit's sample points must not follow float noise of its inputs (an outline a pixel
    longer)."""
    if len(items) <= max_n:
        return items
    return items[np.round(np.linspace(0, len(items) - 1, max_n)).astype(np.int64)]


def contour_points(mask: np.ndarray, max_n: int) -> np.ndarray:
    """At most ``max_n`` points of the outer contours of ``mask`` (pixel corners' coordinates), spread along them."""
    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cs:
        return np.zeros((0, 2))
    return spread(np.concatenate([c[:, 0, :] for c in cs]).astype(np.float64), max_n)


def dist_transform_to(mask: np.ndarray) -> np.ndarray:
    """Distance (work px) of every pixel to the nearest pixel of ``mask`` (0 inside it)."""
    if not mask.any():
        return np.full(mask.shape, float(mask.shape[0]), np.float32)
    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)


def mask_boundary(mask: np.ndarray) -> np.ndarray:
    m = mask.astype(np.uint8)
    return (m - cv2.erode(m, np.ones((3, 3), np.uint8))).astype(bool)


def sample_bilinear(dt: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a distance map at float points (outside: distance to the border added)."""
    s = dt.shape[0]
    q = np.clip(p, 0, s - 1.001)
    x0, y0 = np.floor(q[:, 0]).astype(int), np.floor(q[:, 1]).astype(int)
    fx, fy = q[:, 0] - x0, q[:, 1] - y0
    # the four neighbours taken from the flat map (one index, not two per lookup); the same floats as
    # dt[y0, x0] ... and the same sums in the same order
    flat, i = dt.reshape(-1), y0 * dt.shape[1] + x0
    gx, gy = 1 - fx, 1 - fy
    v = (flat.take(i) * gx * gy + flat.take(i + 1) * fx * gy
         + flat.take(i + dt.shape[1]) * gx * fy + flat.take(i + dt.shape[1] + 1) * fx * fy)
    dx, dy = p[:, 0] - q[:, 0], p[:, 1] - q[:, 1]
    return v + np.sqrt(dx * dx + dy * dy)


def surface_samples(verts: np.ndarray, faces: np.ndarray, n: int = 400, seed: int = 0) -> np.ndarray:
    """Area-uniform points on the mesh [n, 3]."""
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(faces), n, p=area / area.sum())
    a, b = rng.random((2, n))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = tri[idx]
    return t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals: the sum of the area-weighted normals of the faces at each vertex. The sums by
    ``np.bincount`` over the faces' first, second and third corners in turn: the order ``np.add.at`` adds them in,
    to the bit, in under half the time (a body of 13,718 vertices: 9 -> 3.7 ms). Float64."""
    verts = np.asarray(verts, np.float64)
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    idx = np.asarray(faces).T.ravel()
    n = len(verts)
    vn = np.stack([np.bincount(idx, weights=np.tile(fn[:, c], 3), minlength=n) for c in range(3)], 1)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def depth_behind(p3: np.ndarray, hit: np.ndarray, qi: np.ndarray, verts: np.ndarray, normals: np.ndarray,
                 offset: float = 0.0) -> np.ndarray:
    """How deep each point [N, 3] lies behind the tangent plane of its paired body vertex (``verts[qi]``, outward
    ``normals[qi]``), less ``offset`` (m; 0 where not deeper, and where ``hit`` says it has no pair): how far it has
    sunk into the body."""
    return np.where(hit, np.maximum(0.0, -((p3 - verts[qi]) * normals[qi]).sum(1) - offset), 0.0)


def depth_behind_jacobian(depth: np.ndarray, qi: np.ndarray, normals: np.ndarray, dp: np.ndarray) -> np.ndarray:
    """``depth_behind``'s derivative [N, 6] with respect to a rigid motion whose points move by ``dp`` [N, 3, 6]:
    along the paired vertex's inward normal where the point is sunk, 0 elsewhere."""
    return np.where((depth > 0)[:, None], np.einsum("na,nac->nc", -normals[qi], dp), 0.0)


def pair_sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distances [N, M] between points a [N, D] and b [M, D], summed coordinate by coordinate in
    the order ``((a[:, None] - b[None]) ** 2).sum(-1)`` sums them (the same floats, to the bit) without
    its [N, M, D] temporary and its short-axis reduction (a 100 x 180 x 2 one: 0.41 -> 0.06 ms)."""
    d = a[:, None, 0] - b[None, :, 0]
    out = d * d
    for c in range(1, a.shape[1]):
        d = a[:, None, c] - b[None, :, c]
        out += d * d
    return out


def dist_to_polygon(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of points [N,2] to a closed polygon's outline [M,2] (per coordinate: the same floats as the
    [N, M, 2] form, to the bit, in a fraction of its time)."""
    a, b = poly, np.roll(poly, -1, 0)
    ab = b - a
    px, py = p[:, None, 0], p[:, None, 1]
    t = (px - a[None, :, 0]) * ab[None, :, 0]
    t += (py - a[None, :, 1]) * ab[None, :, 1]
    t = np.clip(t / np.maximum(ab[:, 0] * ab[:, 0] + ab[:, 1] * ab[:, 1], 1e-12)[None], 0, 1)
    dx = px - (a[None, :, 0] + t * ab[None, :, 0])
    dy = py - (a[None, :, 1] + t * ab[None, :, 1])
    return np.sqrt(dx * dx + dy * dy).min(1)


def rotation_vector(r: np.ndarray) -> np.ndarray:
    """Axis-angle of a rotation matrix (small-angle safe), without scipy's object overhead."""
    c = np.clip((np.trace(r) - 1) / 2, -1, 1)
    a = math.acos(c)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w * (0.5 if a < 1e-6 else a / (2 * math.sin(a))) if a < math.pi - 1e-4 else w * 0 + a * _axis_pi(r)


def _axis_pi(r: np.ndarray) -> np.ndarray:
    k = int(np.argmax(np.diag(r)))
    v = r[:, k] + np.eye(3)[k]
    return v / np.linalg.norm(v)


def rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """Rodrigues: axis-angle -> matrix."""
    a = float(np.linalg.norm(w))
    if a < 1e-12:
        return np.eye(3)
    k = w / a
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * kx @ kx


def left_jacobian(w: np.ndarray) -> np.ndarray:
    """SO(3)'s left Jacobian at the axis-angle w [..., 3] -> [..., 3, 3]: exp(w + dw) = exp(J_l(w) dw) exp(w) to
    first order."""
    w = np.asarray(w, np.float64)
    a = np.linalg.norm(w, axis=-1)[..., None, None]
    z = np.zeros(w.shape[:-1])
    k = np.stack([z, -w[..., 2], w[..., 1], w[..., 2], z, -w[..., 0], -w[..., 1], w[..., 0], z], -1)
    k = k.reshape(w.shape[:-1] + (3, 3))
    small = a < 1e-6
    safe = np.where(small, 1.0, a)
    c1 = np.where(small, 0.5, (1 - np.cos(safe)) / safe ** 2)
    c2 = np.where(small, 1.0 / 6.0, (safe - np.sin(safe)) / safe ** 3)
    return np.eye(3) + c1 * k + c2 * (k @ k)


def point_jacobian(p3: np.ndarray, t: np.ndarray, jl: np.ndarray) -> np.ndarray:
    """d p3 / d x [N, 3, 6] of points p3 = exp(w) r0 q + t0 + d, x = (w, d): -[p3 - t]_x J_l(w), then I."""
    w = p3 - t
    cross = np.zeros((len(p3), 3, 3))
    cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    cross[:, 1, 0], cross[:, 2, 0], cross[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    out = np.empty((len(p3), 3, 6))
    out[:, :, :3] = -cross @ jl
    out[:, :, 3:] = np.eye(3)
    return out


def sample_bilinear_grad(dt: np.ndarray, p: np.ndarray) -> np.ndarray:
    """d sample_bilinear(dt, p) / d p [N, 2] (within a cell; outside the map, the added distance's)."""
    s = dt.shape[0]
    q = np.clip(p, 0, s - 1.001)
    x0, y0 = np.floor(q[:, 0]).astype(int), np.floor(q[:, 1]).astype(int)
    fx, fy = q[:, 0] - x0, q[:, 1] - y0
    flat, i, w = dt.reshape(-1), y0 * dt.shape[1] + x0, dt.shape[1]
    i00, i10, i01, i11 = flat.take(i), flat.take(i + 1), flat.take(i + w), flat.take(i + w + 1)
    g = np.stack([(i10 - i00) * (1 - fy) + (i11 - i01) * fy, (i01 - i00) * (1 - fx) + (i11 - i10) * fx], 1)
    g *= (p == q)
    d = p - q
    n = np.sqrt((d * d).sum(1))
    return g + np.where(n[:, None] > 0, d / np.maximum(n, 1e-12)[:, None], 0.0)


def dist_to_polygon_grad(p: np.ndarray, poly: np.ndarray):
    """Distance of points p [N, 2] to a closed polygon's outline [M, 2] (``dist_to_polygon``) and its gradient
    with respect to the polygon's vertices: -> (d [N], segment index [N], t [N] along it, unit (p - nearest) [N, 2]);
    d d / d poly[k] = -(1 - t) u, d d / d poly[k + 1] = -t u."""
    a, b = poly, np.roll(poly, -1, 0)
    ab = b - a
    t = ((p[:, None, 0] - a[None, :, 0]) * ab[None, :, 0] + (p[:, None, 1] - a[None, :, 1]) * ab[None, :, 1])
    t = np.clip(t / np.maximum((ab * ab).sum(1), 1e-12)[None], 0, 1)
    dx = p[:, None, 0] - (a[None, :, 0] + t * ab[None, :, 0])
    dy = p[:, None, 1] - (a[None, :, 1] + t * ab[None, :, 1])
    d2 = dx * dx + dy * dy
    seg = d2.argmin(1)
    rows = np.arange(len(p))
    d = np.sqrt(d2[rows, seg])
    u = np.stack([dx[rows, seg], dy[rows, seg]], 1) / np.maximum(d, 1e-12)[:, None]
    return d, seg, t[rows, seg], u


def hull_outline_terms(edge: np.ndarray, uv: np.ndarray, duv: np.ndarray):
    """The fits' coverage residuals: each of the mask's free outline points ``edge`` [M, 2] at its distance to the
    convex hull of the projected points ``uv`` [N, 2] (over sqrt(M)), and their Jacobian [M, 6] from the points'
    ``duv`` [N, 2, 6] (each distance moves with the hull's two vertices of its nearest side)."""
    hull = cv2.convexHull(uv.astype(np.float32), returnPoints=False)[:, 0]
    d, seg, t, u = dist_to_polygon_grad(edge, uv[hull])
    m = math.sqrt(len(edge))
    ja = np.einsum("na,nac->nc", u, duv[hull[seg]])
    jb = np.einsum("na,nac->nc", u, duv[hull[(seg + 1) % len(hull)]])
    return d / m, -((1 - t)[:, None] * ja + t[:, None] * jb) / m


def mask_box(mask: np.ndarray) -> np.ndarray:
    """Tight [x, y, w, h] of a bool mask (OpenCV's boundingRect: ~10x faster than np.nonzero)."""
    m = np.ascontiguousarray(mask, dtype=bool).view(np.uint8)
    return np.array(cv2.boundingRect(m), np.float64)


def box_pixels(box, shape) -> np.ndarray:
    """A bool mask of ``shape`` (h, w) true on the pixels an [x, y, w, h] box (photo px) covers, cut at the edges."""
    h, w = shape[:2]
    x, y, bw, bh = (float(v) for v in box)
    out = np.zeros((h, w), bool)
    rows = slice(int(max(0, np.floor(y))), int(min(h, np.ceil(y + bh))))
    out[rows, int(max(0, np.floor(x))):int(min(w, np.ceil(x + bw)))] = True
    return out


def mask_boxes(masks) -> tuple:
    """Each mask's box (None for a missing mask): worked out once a request (3 ms each at 12 MP)."""
    return tuple(mask_box(m) if m is not None else None for m in masks)
