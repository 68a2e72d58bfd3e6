"""Clothes: the body's surface moved out along its normals to the person's mask (torch-free).

The network and the pose fit give an unclothed body; the person in a photo wears clothes (and hair), so the
person's mask reaches a few centimetres beyond the body's outline on both sides of a limb. This fit reads that
margin and moves the body's surface out by it, per body part, the parts blended by the skinning weights (so a
sleeve's thickness fades into the shoulder's): a displacement along the vertex normals, as SMPL+D models a
clothed person (Alldieck et al., CVPR 2018), kept to one offset per part so that the mask's noise cannot carve
the surface.

Each part's offset is read from its outline vertices (where the projected body's outline runs): the signed
distance from the vertex's projection to the mask's edge (positive where the mask reaches beyond it), turned into
metres along the normal. A part's offset is a low quantile of its vertices' margins (``CLOTHES_QUANTILE``), so a
limb the pose put beside its mask (one side's vertices outside the mask, the other's far inside) gets none: only
a margin all round is a garment. Outline vertices whose mask edge beyond them is the object's mask (the object
may hide the person there) or the photo's border tell nothing and do not count; a part with too few that tell
(hidden, out of the photo, or inside the outline) takes the median of the other parts' offsets. The offset is at
most ``CLOTHES_MAX_M`` and never negative (where the body reaches beyond its mask, that is the pose's or the
shape's matter, not the clothes'). Where the object touches or sinks into the body the garment is pressed flat
(``pressed``). The joints do not move (they are the skeleton's)."""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from hoitg.core.common.work_grid import View, depth_behind, dist_transform_to, sample_bilinear
from hoitg.core.fit.pose import BODY_JOINTS, within_fit

CLOTHES_MAX_M = 0.03  # the most a garment adds to the body's surface (a coat, hair)
CLOTHES_QUANTILE = 0.4  # a part's offset: this quantile of its outline vertices' margins
CLOTHES_MIN_VOTES = 12  # a part with fewer outline vertices that tell takes the other parts' median
CLOTHES_CLEARANCE_M = 0.005  # a garment ends this far from the object it touches (pressed flat under it)


@dataclass
class Clothes:
    offsets_m: np.ndarray  # [22] per body part (joint), metres
    per_vertex_m: np.ndarray  # [V]
    votes: int  # outline vertices that told


@lru_cache(maxsize=4)
def part_weights(body) -> np.ndarray:
    """[V, 22]: the body model's skinning weights with every joint beyond the body's 22 (the fingers) folded into
    the body joint it hangs from (its wrist: ``pose.within_fit``, as the pose fit carries them), normalised (once
    per body model)."""
    w = np.asarray(body.lbs_weights, np.float64)
    out = np.zeros((len(w), BODY_JOINTS))
    for j, a in enumerate(within_fit(body, np.arange(w.shape[1]))):
        out[:, a] += w[:, j]
    return out / np.maximum(out.sum(1, keepdims=True), 1e-12)


def fit_clothes(verts, normals, weights, sil, hw, ow, valid, view: View) -> Clothes:
    """The per-part offsets of the body ``verts`` [V, 3] (camera frame; ``normals`` its unit vertex normals,
    ``weights`` [V, P] its part weights, rows summing to 1; ``sil`` its silhouette) toward the person's mask ``hw``
    on the work grid (``ow``: the object's, which may hide the person; ``valid``: the grid's pixels in the
    photo)."""
    blocked = ~valid if ow is None else (~valid | ow)
    uv = view.project(verts)
    on_outline = sample_bilinear(dist_transform_to(~sil), uv) < 1.5
    eps = 1e-3
    du = view.project(verts + eps * normals) - uv
    px_per_m = np.linalg.norm(du, axis=1) / eps  # how far the projection moves per metre along the normal
    full = view.fx / np.maximum(verts[:, 2], 1e-3)
    grazing = px_per_m > 0.7 * full  # the normal lies mostly across the view: the vertex makes the outline
    use = on_outline & grazing
    if not use.any():
        return Clothes(np.zeros(weights.shape[1]), np.zeros(len(verts)), 0)
    u = du[use] / np.maximum(np.linalg.norm(du[use], axis=1, keepdims=True), 1e-12)
    p = uv[use]
    # the mask's signed distance: the distance maps count from pixel centres, so the difference is 1 at the last
    # pixel inside and -1 at the first outside; the edge lies halfway (0), half a pixel from either centre
    sd = sample_bilinear(dist_transform_to(~hw), p) - sample_bilinear(dist_transform_to(hw), p)
    margin = np.where(np.abs(sd) <= 1.0, 0.5 * sd, sd - 0.5 * np.sign(sd))  # px beyond the vertex, to the edge
    q = np.round(p + u * (np.maximum(margin, 0.0) + 1.5)[:, None]).astype(np.int64)
    s = view.size
    inside = (q[:, 0] >= 0) & (q[:, 0] < s) & (q[:, 1] >= 0) & (q[:, 1] < s)
    told = inside.copy()
    told[inside] = ~blocked[q[inside, 1], q[inside, 0]]
    votes_m = margin[told] / px_per_m[use][told]
    part = np.argmax(weights[use][told], 1)
    order = np.lexsort((votes_m, part))  # by part, then by margin
    votes_m, part = votes_m[order], part[order]
    starts = np.searchsorted(part, np.arange(weights.shape[1] + 1))
    offsets = np.full(weights.shape[1], np.nan)
    for j in range(weights.shape[1]):
        v = votes_m[starts[j]:starts[j + 1]]  # sorted
        if len(v) >= CLOTHES_MIN_VOTES:
            x = CLOTHES_QUANTILE * (len(v) - 1)  # numpy's default (linear) quantile
            i = int(x)
            at = v[i] + (x - i) * (v[min(i + 1, len(v) - 1)] - v[i])
            offsets[j] = float(np.clip(at, 0.0, CLOTHES_MAX_M))
    seen = np.isfinite(offsets)
    # a part the photo does not show (hidden, out of the photo, or inside the outline) wears what the others do
    offsets[~seen] = float(np.median(offsets[seen])) if seen.any() else 0.0
    return Clothes(offsets, weights @ offsets, int(told.sum()))


def pressed(offsets: np.ndarray, verts: np.ndarray, normals: np.ndarray, obj_pts: np.ndarray) -> np.ndarray:
    """The per-vertex ``offsets`` [V] where the object (its surface samples ``obj_pts``) presses on the garment:
    a body vertex moves out at most to ``CLOTHES_CLEARANCE_M`` from the object, and not at all near the object
    where it already lies inside the body (a vertex whose nearest object point is behind its surface): within
    that point's depth plus the largest offset, so that the clothed surface does not close over it (which would
    make it sink deeper)."""
    near = offsets > 0
    if not near.any() or not len(obj_pts):
        return offsets
    from scipy.spatial import cKDTree

    out = offsets.copy()
    reach = CLOTHES_MAX_M + CLOTHES_CLEARANCE_M
    lo, hi = verts.min(0) - reach, verts.max(0) + reach  # only what lies near the body counts
    pts = obj_pts[np.all((obj_pts > lo) & (obj_pts < hi), 1)]
    if not len(pts):
        return out
    lo, hi = pts.min(0) - reach, pts.max(0) + reach
    moved = np.nonzero(near & np.all((verts > lo) & (verts < hi), 1))[0]  # the vertices that may reach it
    if not len(moved):
        return out
    gap, idx = cKDTree(pts).query(verts[moved], distance_upper_bound=reach)
    hit = np.isfinite(gap)
    out[moved[hit]] = np.minimum(out[moved[hit]], np.maximum(gap[hit] - CLOTHES_CLEARANCE_M, 0.0))
    # how deep each vertex's nearest object point lies behind the vertex's surface (0 where none is near)
    depth = depth_behind(pts[np.where(hit, idx, 0)], hit, moved, verts, normals)
    sunk = depth > 0
    if sunk.any():  # the object's points inside the body, and how deep: no vertex within depth + reach moves
        g_in, j = cKDTree(pts[idx[sunk]]).query(verts[moved], distance_upper_bound=depth[sunk].max() + reach)
        close = np.isfinite(g_in)
        stay = np.zeros(len(moved), bool)
        stay[close] = g_in[close] < depth[sunk][j[close]] + reach
        out[moved[stay]] = 0.0
    return out
