"""The object's pose found where the photo shows it: a global, interaction-aware search. Torch-free.

On a real photo the network's object pose can be far off (it learnt from renders), so the refinement
does not only polish the network's answer: it searches, and keeps the network's answer only where the
photo agrees with it.

1. **Contact** (``infer_contact``): which body parts touch the object. The request's ``contact`` field
   when sent; else from the photo: a hand whose projected wrist or finger joints (or the person model's
   wrist landmark) lie on or within 8% of the person's height of the object's mask; the pelvis when the
   hips are next to the mask, the object's pixels lie under them and its top under the hips is at hip
   height (a seat, not a box held at the waist); the back when the object lies against the torso and no
   hand is on it; the feet when it lies at and below them. Parts the request names must each touch (their
   mean distance counts); parts the photo suggests count as the pelvis, back and feet each and the hands
   as the nearer one (a hand next to a mask may only be near it). Where the mask was cut from the
   request's ``object_box``, the person's pixels inside the box count as the object's for this.
2. **Hypotheses**: rotations covering SO(3) (a seeded uniform set: 240; ``thorough`` 1,000), the object
   upright (its -y axis) along the camera's and the person's vertical with 24 turns each (36), and the
   network's own; for a template with symmetries (``hoitg.core.bundle.symmetry``: a box turned over is the
   same box) one pose of each look-alike set, as densely, and the answer is the look-alike pose nearest the
   network's rotation. Each is put on the object mask's ray at the depth of the touching parts (else of the
   person's surface next to the object), so its size in the photo follows from the template's metric
   size; its place in the image is the best 2D shift of its silhouette (splatted surface points) against
   the mask (one FFT correlation over an object-centred grid of COARSE_PX, occlusion-aware: the person's
   pixels neither reward nor penalise).
3. The best by that IoU get their **depth** along the viewing ray from the contact (the parts within 2 cm
   of the surface) and the depth order (where the photo shows the person, the object lies behind the
   person's surface); the best of those by their filled silhouette's IoU on a finer grid (FINE_PX) are
   **refined** in 6 DoF (least squares with soft-L1): silhouette (points inside the mask or where the
   person hides it, the mask's outline on the projected outline), contact, no point inside the body,
   depth order.
4. **Selection, not gates**: the network's candidate is its answer fitted locally (bounded changes, the
   contact it predicted kept: ``hoitg.core.fit.refine.fit_object``); it scores its IoU plus
   ``W_NETWORK * trust``, where the trust (0..1) grows with that IoU from TRUST_FROM to TRUST_FULL (in its
   own distribution the network agrees at 0.6-0.95 and its depth is the better guess; where it is lost it
   agrees at 0.1-0.5), less ``(1 - trust)`` times the contact's cost beyond NETWORK_CONTACT_TOL_M (10 cm: a lost
   network's pose far from every touching part does not win for want of that cost). Every search candidate, as
   placed and as refined, scores ``IoU - W_CONTACT * min(1, contact excess over 2 cm / 10 cm) - W_PENETRATION *
   min(1, penetration over 1 cm / 10 cm)`` (the
   penetration on 2,000 surface samples, ``Scene.sunk_m``: as densely as a user's check). Every candidate,
   the network's too, also pays the upright prior, ``W_UPRIGHT * min(1, tilt over 25 degrees / 65 degrees)``,
   the tilt being its up axis' angle from the nearer of the camera's and the person's vertical (spheres
   excepted): of two poses whose outlines look alike (a box or a backpack upside down, a stool on its side)
   the one standing wins; it is small (0.05), so the photo still decides where the outlines differ. The
   coarse ranking of the hypotheses pays it too, so that upright ones reach the refinement. Where the person sits
   on the object or leans back against it (pelvis or back contact) and its catalog declares a ``front`` (a chair's:
   the way its sitter faces, away from the back), the facing prior costs ``W_FACING * min(1, the front's angle
   from the person's forward about the person's vertical, over 45 degrees / 135 degrees)``: seen from the front,
   a chair whose back the person hides and the same chair turned round (its back in front of the person, where
   the photo shows the person) have nearly the same outline. The best score is
   the answer; where it sinks into the body it is pushed out (along the body's normals, or
   along its viewing ray, which keeps its outline) if that does not lower its score, and what still sinks in
   is fitted once more against the body as a wall (``_wall_fit``: silhouette, contact, depth order, every
   sunk sample pushed out), kept where the score does not fall. Every random draw is
   seeded and the local fits start from poses rounded to 1 mm / 1 mrad: the same request gives the same
   answer, and float noise of the network's outputs does not flip it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.spatial import cKDTree

from hoitg.core.fit import solve_terms
from hoitg.core.bundle.symmetry import Symmetry, stabiliser, template_symmetry, tilt_turns
from hoitg.core.common.joints import JOINT_NAMES
from hoitg.core.fit.scoring import HAND_JOINTS, body_axes, contact_points
from hoitg.core.common.work_grid import (View, box_pixels, depth_behind, depth_behind_jacobian, dist_to_polygon,
                                  dist_transform_to, hull_outline_terms, left_jacobian, pair_sq_dist, point_jacobian,
                                  rotation_from_vector, rotation_vector, sample_bilinear, sample_bilinear_grad,
                                  silhouette, surface_samples, vertex_normals)

CONTACT_PARTS = ("hands", "left_hand", "right_hand", "pelvis", "back", "feet")
# objects whose outline is the same from every side: one rotation is enough
SPHERES = ("basketball", "yogaball")
# the cover of SO(3) modulo a symmetry (rotation_hypotheses): an axis of any turn leaves a sphere of directions
# (2 of the 3 dimensions), so 1/AXIS_COVER_SHARE as many; never fewer than MIN_COVER
MIN_COVER, AXIS_COVER_SHARE = 24, 8
COARSE_PX, FINE_PX = 64, 128
# the grids reach this share of the object's projected size (its template's diameter at the person's depth) beyond
# the visible mask's side: a pose that sticks out of what the photo shows must be seen to (a chair mostly hidden by
# its sitter, fitted with its back out in the open beside him, scored 0.54 on the grid and 0.27 in the photo);
# more (0.75, 1.0) loses the grid's resolution on small masks (a stool under its sitter 0.79 -> 0.29 at 1.0)
OBJECT_EXTENT_SHARE = 0.5
# the selection's score (the module's docstring, point 4): a search candidate's IoU - W_CONTACT * contact
# excess / 10 cm - W_PENETRATION * penetration / 10 cm (each capped at 1); the network's IoU + W_NETWORK * trust
W_CONTACT, W_PENETRATION, W_NETWORK = 0.4, 0.4, 0.25
PENETRATION_TOL_M = 0.01
NETWORK_PENETRATION_TOL_M = 0.02  # the network's own contacts sink in by a cm or two where it is right
ORDER_TOL_M = 0.02
TRUST_FROM, TRUST_FULL = 0.5, 0.8
# the upright prior (the module's docstring, point 4): a catalog object (its up: -y in its frame) standing or held
# further than UPRIGHT_TOL_DEG from both the camera's and the person's vertical costs W_UPRIGHT * (the excess / the
# rest of the way to 90 degrees, capped at 1)
W_UPRIGHT, UPRIGHT_TOL_DEG = 0.05, 25.0
# the facing prior (the module's docstring, point 4): where the person sits on or leans back against an object whose
# catalog declares its front (a chair: the seat away from the back), that front turned (about the person's vertical)
# further than FACING_TOL_DEG from the way the person faces costs W_FACING * (the excess / the rest of the way to 180)
W_FACING, FACING_TOL_DEG = 0.1, 45.0
FACING_PARTS = ("pelvis", "back")
CONTACT_TOL_M = 0.02
# the network's candidate pays the contact's cost only beyond this, and times (1 - its trust) (``network_score``)
NETWORK_CONTACT_TOL_M = 0.10
_J = {n: i for i, n in enumerate(JOINT_NAMES)}


@dataclass
class Budget:
    rotations: int = 240
    yaw_steps: int = 24
    depth_candidates: int = 16
    fine_candidates: int = 8
    # the candidates refined in 6 DoF: 3 since session 14 (2 left the black office chair of the real photos
    # to a coin flip between a chair lying on its side and one standing off its mask; one more local fit, ~35 ms)
    refine_top: int = 3
    max_nfev: int = 10

    @classmethod
    def for_mode(cls, mode: str) -> "Budget":
        return cls(1000, 36, 48, 24, 8, 40) if mode == "thorough" else cls()


@dataclass
class ObjectFit:
    rotation: np.ndarray
    translation: np.ndarray
    score: float
    iou: float
    contact_m: float | None
    penetration_m: float
    source: str  # "network" or "search"
    contact_parts: list = field(default_factory=list)
    contact_source: str = "none"
    hypotheses: int = 0
    trust: float = 0.0
    human_shift: np.ndarray | None = None  # [3] m: the person moved out of the object (``separate``)


def mask_pixels(mask: np.ndarray):
    """(xs, ys) of a photo-sized mask's pixels, read inside its bounding box only."""
    bx, by, bw, bh = cv2.boundingRect(mask.astype(np.uint8))
    ys, xs = np.nonzero(mask[by:by + bh, bx:bx + bw])
    return xs + bx, ys + by


def object_views(om: np.ndarray, focal, principal, object_px: float = 0.0):
    """The coarse and fine grids over the object mask's box: 1.8x its larger side, at least 24 px, and at least
    that side plus ``OBJECT_EXTENT_SHARE`` of ``object_px`` (the object's projected size where it stands)."""
    xs, ys = mask_pixels(om)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(24.0, 1.8 * max(x1 - x0, y1 - y0), max(x1 - x0, y1 - y0) + OBJECT_EXTENT_SHARE * object_px)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return [View.from_answer((cx - side / 2, cy - side / 2, side), focal, principal, s) for s in (COARSE_PX, FINE_PX)]


# ------------------------------------------------------------------ contact
def parse_contact(value) -> list[str] | None:
    """A request's ``contact``: a comma-separated string or a list of parts -> the parts (ValueError
    naming the bad one); ``none`` -> [] (no part touches)."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    items = [x.strip().lower() for x in value.split(",")] if isinstance(value, str) else list(value)
    if items == ["none"]:
        return []
    bad = [x for x in items if x not in CONTACT_PARTS]
    if bad:
        raise ValueError(f"contact takes {', '.join(CONTACT_PARTS)} (comma-separated) or none, not {bad[0]!r}")
    return sorted(set(items))


def _mask_distance(mask: np.ndarray):
    """A function: photo points [N, 2] -> their distance (px) to the mask (0 inside)."""
    bx, by, bw, bh = cv2.boundingRect(mask.astype(np.uint8))
    m = np.pad(mask[by:by + bh, bx:bx + bw].astype(np.uint8), 1)
    edge = np.argwhere(m - cv2.erode(m, np.ones((3, 3), np.uint8)))[:, ::-1].astype(np.float64) + [bx - 1, by - 1]
    if len(edge) > 4000:
        edge = edge[:: len(edge) // 4000 + 1]
    tree = cKDTree(edge)
    h, w = mask.shape

    def dist(p):
        p = np.asarray(p, np.float64)
        d = tree.query(p)[0]
        ij = np.round(p).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        inside = np.zeros(len(p), bool)
        inside[ok] = mask[ij[ok, 1], ij[ok, 0]]
        return np.where(inside, 0.0, d)
    return dist


def infer_contact(joints, om, hm, focal, principal, landmarks_px=(), box=None) -> list[str]:
    """The body parts that touch the object, from the photo (see the module's docstring). A hand is
    its projected wrist and finger joints and, where the person model saw it, its wrist landmark. ``box``
    ([x, y, w, h]): the request's ``object_box`` where the object's mask was cut from it; a mask cut from a box
    leaves out the person's pixels, where the hand holding the object, the back under a backpack or the lap on
    a seat lie, so the person's pixels inside the box count as the object's here."""
    j = np.asarray(joints, np.float64)
    if box is not None and hm is not None:
        om = om | (box_pixels(box, om.shape) & hm)
    uv = j[:, :2] / np.maximum(j[:, 2:3], 1e-3) * np.asarray(focal) + np.asarray(principal)
    seen = {jj: np.array([x, y]) for jj, x, y, w in landmarks_px or () if w >= 0.5}
    if hm is not None and hm.any():
        ys = np.nonzero(hm.any(1))[0]
        height = float(ys.max() - ys.min() + 1)
    else:
        height = float(np.ptp(uv[:22, 1])) * 1.15
    height = max(height, 20.0)
    dist = _mask_distance(om)
    parts = []
    for side in ("left", "right"):
        pts = uv[HAND_JOINTS[side]]
        if _J[f"{side}_wrist"] in seen:
            pts = np.concatenate([pts, seen[_J[f"{side}_wrist"]][None]])
        if dist(pts).min() <= 0.08 * height:
            parts.append(f"{side}_hand")
    # sitting: the hips on or next to the object, with the object's pixels under them
    pel = uv[_J["pelvis"]]
    xs, ys = mask_pixels(om)
    column = np.abs(xs - pel[0]) < 0.1 * height
    below = column & (ys > pel[1]) & (ys < pel[1] + 0.45 * height)
    # the object's top under the hips lies at the hips (a seat), not well above them (a box held at the waist)
    top = ys[column].min() if column.any() else np.inf
    if (dist(pel[None])[0] <= 0.15 * height and below.sum() > 0.05 * len(xs)
            and pel[1] - 0.06 * height <= top <= pel[1] + 0.2 * height):
        parts.append("pelvis")
    if not parts:
        ankles = uv[[_J["left_ankle"], _J["right_ankle"]]]
        feet = uv[[_J[n] for n in ("left_ankle", "right_ankle", "left_big_toe", "right_big_toe", "left_heel",
                                   "right_heel")]]
        torso = np.linspace(uv[_J["pelvis"]], uv[_J["neck"]], 8)
        if dist(torso).min() <= 0.08 * height:
            parts.append("back")
        elif dist(feet).min() <= 0.03 * height and ys.mean() > ankles[:, 1].mean():
            parts.append("feet")
    if parts == ["left_hand", "right_hand"]:
        parts = ["hands"]
    return parts


def _contact_sets(joints, parts) -> list[np.ndarray]:
    sets = []
    for p in parts:
        sets.extend(contact_points(joints, "both_hands" if p == "hands" else p))
    return sets


# ------------------------------------------------------------------ hypotheses
def rotation_hypotheses(name: str, r_net, up_dirs, budget: Budget, seed: int = 0, extra=(),
                        sym: Symmetry | None = None) -> np.ndarray:
    """[N, 3, 3]: the network's rotation first, then ``extra`` (the network's turned as the pose stage turned
    the body), the upright turns about each of ``up_dirs`` and a seeded uniform cover of SO(3). Modulo the
    template's symmetry ``sym`` (``hoitg.core.bundle.symmetry``): one pose of each look-alike set, as densely:
    the cover's size divided by the symmetry's order, the upright turns by those about the up axis (one where any
    turn about it is; none but the network's for a sphere)."""
    from scipy.spatial.transform import Rotation

    rots = [np.asarray(r_net, np.float64)] + [np.asarray(r, np.float64) for r in extra]
    if name in SPHERES or (sym is not None and sym.sphere):
        return np.stack(rots)
    up_turns, cover = budget.yaw_steps, budget.rotations
    if sym is not None and not sym.trivial:
        y_axis = sym.axis is not None and abs(abs(sym.axis[1]) - 1) < 1e-6
        up_turns = 1 if y_axis else max(1, budget.yaw_steps // stabiliser(sym))
        cover = max(MIN_COVER, budget.rotations // (len(sym.rotations) * (AXIS_COVER_SHARE if sym.axis is not None else 1)))
    for up in up_dirs:  # the object's up (-y in its frame) along ``up``
        up = up / np.linalg.norm(up)
        # a rotation taking -y to up, then turns about up
        base = _align(np.array([0.0, -1.0, 0.0]), up)
        for k in range(up_turns):
            a = 2 * math.pi * k / budget.yaw_steps
            rots.append(_axis_angle(up, a) @ base)
    rots.extend(Rotation.random(cover, random_state=seed).as_matrix())
    return np.stack(rots)


def _axis_angle(axis, a) -> np.ndarray:
    k = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * kx @ kx


def _align(a, b) -> np.ndarray:
    """The smallest rotation taking unit vector a to b."""
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-9:
        return np.eye(3) if c > 0 else _axis_angle(np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else
                                                   np.array([0, 0, 1.0]), math.pi)
    return _axis_angle(v, math.atan2(np.linalg.norm(v), c))


def _splat(uv: np.ndarray, size: int) -> np.ndarray:
    """[H, P, 2] grid points -> [H, size, size] bool occupancy (each hypothesis' points, dilated 3x3 then
    closed: the silhouette of a dense point set)."""
    h = uv.shape[0]
    out = np.zeros((h, size + 2, size + 2), bool)
    ij = np.round(uv).astype(np.int64)
    ok = (ij[..., 0] >= 0) & (ij[..., 0] < size) & (ij[..., 1] >= 0) & (ij[..., 1] < size)
    hh = np.broadcast_to(np.arange(h)[:, None], ij.shape[:2])
    out[hh[ok], ij[..., 1][ok] + 1, ij[..., 0][ok] + 1] = True

    def grow(a, op):  # 3x3 dilation (np.logical_or) or erosion (np.logical_and), the border kept; separable:
        # a row of three, then a column of three of those (the same cells as the 3x3 square, in 4 passes, not 8)
        row = a.copy()
        op(a[:, :, :-2], a[:, :, 1:-1], out=row[:, :, 1:-1])
        op(row[:, :, 1:-1], a[:, :, 2:], out=row[:, :, 1:-1])
        b = a.copy()
        op(row[:, :-2, 1:-1], row[:, 1:-1, 1:-1], out=b[:, 1:-1, 1:-1])
        op(b[:, 1:-1, 1:-1], row[:, 2:, 1:-1], out=b[:, 1:-1, 1:-1])
        return b
    out = grow(grow(grow(out, np.logical_or), np.logical_or), np.logical_and)
    return out[:, 1:-1, 1:-1]


def _best_shifts(sil: np.ndarray, om: np.ndarray, region: np.ndarray, max_shift: int):
    """For each silhouette [H, s, s]: the integer shift (dx, dy) maximising |sil & om| - |sil & bg| (bg:
    the region outside the mask; one FFT correlation), and the IoU there (the region only)."""
    from scipy import fft

    h, s = sil.shape[0], sil.shape[1]
    n = fft.next_fast_len(s + max_shift + 1)
    w = om.astype(np.float32) - (region & ~om).astype(np.float32)
    fs = fft.rfft2(sil.astype(np.float32), s=(n, n), workers=-1)
    c_w = fft.irfft2(fs.conj() * fft.rfft2(w, s=(n, n))[None], s=(n, n), workers=-1)
    sh = np.arange(-max_shift, max_shift + 1)  # shift (dx, dy) lands at index (dy mod n, dx mod n)
    sub = c_w[:, sh[:, None] % n, sh[None, :] % n]
    flat = sub.reshape(h, -1).argmax(1)
    dy, dx = sh[flat // len(sh)], sh[flat % len(sh)]
    # the IoU at that shift: the silhouette moved by (dx, dy) (pixels moved off the grid are lost)
    pad = np.zeros((h, s + 2 * max_shift, s + 2 * max_shift), bool)
    pad[:, max_shift:max_shift + s, max_shift:max_shift + s] = sil
    omr = om & region
    n_om = int(omr.sum())
    ious = np.empty(h)
    for k in range(h):
        y0, x0 = max_shift - dy[k], max_shift - dx[k]
        moved = pad[k, y0:y0 + s, x0:x0 + s]
        inter = np.count_nonzero(moved & omr)
        union = np.count_nonzero(moved & region) + n_om - inter
        ious[k] = inter / union if union else 0.0
    return np.stack([dx, dy], 1).astype(np.float64), ious


# ------------------------------------------------------------------ the scene the object must fit
class Scene:
    """What every hypothesis is scored against: the object's grids and masks, the person's surface
    (depth map and nearby vertices), the touching parts' points."""

    def __init__(self, tmpl_v, tmpl_f, om, hm, image_hw, focal, principal, human_v, human_f, joints, parts,
                 seed: int = 0, contact_all: bool = True, up_dirs=(), sphere: bool = False, human_normals=None,
                 sym: Symmetry | None = None, front=None):
        self.tmpl_v, self.tmpl_f = np.asarray(tmpl_v, np.float64), np.asarray(tmpl_f)
        self.hv = np.asarray(human_v, np.float64)
        self.radius = float(np.linalg.norm(tmpl_v, axis=1).max())
        # the grids: the object's projected size taken where the person stands (their median depth)
        diameter_px = 2 * self.radius * float(np.mean(focal)) / max(float(np.median(self.hv[:, 2])), 0.2)
        self.coarse, self.fine = object_views(om, focal, principal, diameter_px)
        self.sil_v, self.sil_f = coarse_mesh(self.tmpl_v, self.tmpl_f)
        self.pts = surface_samples(tmpl_v, tmpl_f, 500, seed)
        self.pts_coarse = self.pts[:400]
        self.pts_dense = surface_samples(tmpl_v, tmpl_f, 2000, seed + 1)
        self.hn = vertex_normals(self.hv, human_f) if human_normals is None else np.asarray(human_normals, np.float64)
        self.contact_sets = _contact_sets(joints, parts)
        # which of the point sets is a hand (both_hands/hands give one set per hand)
        self.hand_set = [h for p in parts for h in ([True, True] if p == "hands" else [p.endswith("_hand")])]
        self.contact_all = contact_all
        self.up_dirs = [np.asarray(u, np.float64) / np.linalg.norm(u) for u in up_dirs]
        self.sphere = sphere or (sym is not None and sym.sphere)
        # the upright prior asks whether any look-alike pose stands (a box upside down stands as well)
        self.tilt_turns = tilt_turns(sym) if sym is not None and not sym.trivial else None
        # the facing prior: (the template's front, the person's up and forward) where it applies
        self.facing = None
        if front is not None and any(p in FACING_PARTS for p in parts):
            up, _, forward = body_axes(joints)
            self.facing = (np.asarray(front, np.float64) / np.linalg.norm(front), up, forward)
        self.grids = {}
        for name, g in (("coarse", self.coarse), ("fine", self.fine)):
            o, h = g.to_work(om), g.to_work(hm) if hm is not None else np.zeros((g.size, g.size), bool)
            valid = g.valid(image_hw)
            zb = self._zbuf(g)
            # depth order: where the photo shows the person (away from its outline, which the meshes never
            # match exactly) the object lies behind the person's surface
            inner = cv2.erode(h.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=1 if name == "coarse" else 2)
            self.grids[name] = dict(om=o & valid, hm=h & valid, region=valid & ~(h & ~o), valid=valid,
                                    z_behind=np.where(inner.astype(bool), zb, np.inf))
        fg = self.grids["fine"]
        fg["dt_allowed"] = dist_transform_to(fg["om"] | fg["hm"] | ~fg["valid"])
        edge = _hull_edge(fg["om"], fg["hm"], fg["valid"])
        self.edge = edge
        # the person's surface near the object: for penetration
        centre = self.fine.ray(np.array([self.fine.size / 2] * 2))
        self.near = None
        self.depth_ref = self._depth_ref()
        c3 = centre * self.depth_ref
        near = np.nonzero(np.linalg.norm(self.hv - c3, axis=1) < self.radius + 0.3)[0]
        if len(near):  # 32 points a leaf: the same pairs as the default 16, a quarter faster (2,000 samples a query)
            self.near, self.tree_h = near, cKDTree(self.hv[near], leafsize=32)

    def upright_penalty(self, rots: np.ndarray) -> np.ndarray:
        """[N] the score's cost of each rotation [N, 3, 3] tilting the object's up (-y) away from both verticals
        (``up_dirs``: unit vectors, camera frame); none for a sphere or without verticals."""
        rots = np.asarray(rots, np.float64).reshape(-1, 3, 3)
        if not self.up_dirs or self.sphere:
            return np.zeros(len(rots))
        excess = (tilt_deg(rots, self.up_dirs, self.tilt_turns) - UPRIGHT_TOL_DEG) / (90.0 - UPRIGHT_TOL_DEG)
        return W_UPRIGHT * np.clip(excess, 0.0, 1.0)

    def facing_penalty(self, rots: np.ndarray) -> np.ndarray:
        """[N] the score's cost of each rotation [N, 3, 3] turning the template's front away from the way the person
        sitting on it (or leaning back against it) faces, about the person's vertical; none where the prior does
        not apply (no declared front, no pelvis or back contact). A front turned near the vertical counts as 90
        degrees off (the upright prior is the one that judges such a pose)."""
        rots = np.asarray(rots, np.float64).reshape(-1, 3, 3)
        if self.facing is None:
            return np.zeros(len(rots))
        front, up, forward = self.facing
        f = rots @ front
        f = f - np.outer(f @ up, up)
        n = np.linalg.norm(f, axis=1)
        cos = np.where(n > 0.3, (f @ forward) / np.maximum(n, 1e-9), 0.0)
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        return W_FACING * np.clip((angle - FACING_TOL_DEG) / (180.0 - FACING_TOL_DEG), 0.0, 1.0)

    def prior_penalty(self, rots: np.ndarray) -> np.ndarray:
        """[N] the rotation priors' cost: upright (``upright_penalty``) and facing (``facing_penalty``)."""
        return self.upright_penalty(rots) + self.facing_penalty(rots)

    def prior(self, r) -> float:
        """``prior_penalty`` of one rotation."""
        return float(self.prior_penalty(r)[0])

    def _zbuf(self, g: View) -> np.ndarray:
        """The person's nearest depth per grid pixel (inf where the mesh does not project)."""
        uv = g.project(self.hv)
        ij = np.round(uv).astype(np.int64)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < g.size) & (ij[:, 1] >= 0) & (ij[:, 1] < g.size)
        z = np.full((g.size, g.size), np.inf)
        np.minimum.at(z, (ij[ok, 1], ij[ok, 0]), self.hv[ok, 2])
        z = -cv2.dilate((-np.where(np.isfinite(z), z, -1e6)).astype(np.float32), np.ones((3, 3), np.uint8))
        return np.where(z > 1e5, np.inf, z)

    def _depth_ref(self) -> float:
        """The depth the object starts at: the touching parts', else the person's surface next to the
        object's mask, else the person's median depth."""
        if self.contact_sets:
            return float(np.median(np.concatenate(self.contact_sets)[:, 2]))
        g = self.grids["coarse"]
        uv = self.coarse.project(self.hv)
        big = cv2.dilate(g["om"].astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        ij = np.round(uv).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < self.coarse.size) & (ij[:, 1] >= 0) & (ij[:, 1] < self.coarse.size)
        ok[ok] = big[ij[ok, 1], ij[ok, 0]]
        return float(np.median(self.hv[ok, 2])) if ok.sum() > 10 else float(np.median(self.hv[:, 2]))

    # -- terms, for one pose
    def contact_m(self, p3: np.ndarray) -> float | None:
        """The touching parts' distance to the nearest of the object's points: their mean where the request
        named them (each must touch), the nearest one's where the photo suggested them (a hand next to the
        object's mask may only be near it)."""
        if not self.contact_sets:
            return None
        d = [np.sqrt(pair_sq_dist(s, p3)).min() for s in self.contact_sets]
        return float(self._combine(np.array(d)))

    def _combine(self, d: np.ndarray):
        """Per-part distances [P, ...] -> one: the mean where the request named the parts; where the photo
        suggested them, the pelvis, back and feet each count and the hands as the nearer one."""
        if self.contact_all:
            return d.mean(0)
        hands = [k for k, h in enumerate(self.hand_set) if h]
        body = [k for k, h in enumerate(self.hand_set) if not h]
        parts = [d[k] for k in body] + ([d[hands].min(0)] if hands else [])
        return np.mean(parts, 0)

    def penetration(self, p3: np.ndarray) -> np.ndarray:
        """Per point: how deep it lies inside the body (m, 0 outside)."""
        if self.near is None:
            return np.zeros(len(p3))
        return self.depth_at(p3, *self.body_pairs(p3))

    def body_pairs(self, p3: np.ndarray):
        """Each point's nearest body vertex within 15 cm -> (found [N] bool, the vertex's index [N])."""
        d, q = self.tree_h.query(p3, distance_upper_bound=0.15)
        hit = np.isfinite(d)
        return hit, self.near[np.where(hit, q, 0)]

    def depth_at(self, p3: np.ndarray, hit: np.ndarray, qi: np.ndarray, offset: float = 0.0) -> np.ndarray:
        """How deep each point lies behind its paired body vertex's surface, less ``offset`` (m, 0 outside or
        unpaired; ``work_grid.depth_behind``)."""
        return depth_behind(p3, hit, qi, self.hv, self.hn, offset)

    def sunk_m(self, r, t) -> float:
        """How deep the object at (r, t) sinks into the body at most (m), on its 2,000 dense surface samples:
        as densely as a user's check, which a few hundred samples miss (a chair's leg in a thigh)."""
        return float(self.penetration(self.pts_dense @ np.asarray(r).T + t).max())

    def order(self, p3: np.ndarray, grid: str = "fine") -> np.ndarray:
        """Per point: how far (m, beyond 2 cm) it lies in front of the person's surface where it projects
        onto the person's pixels (away from the person's outline), 0 elsewhere. (The converse, the object's
        nearest point behind the person where the photo shows the object, was tried: with a person mesh
        that is itself off in depth it fought the contact and moved objects 20-50 cm away.)"""
        g = self.coarse if grid == "coarse" else self.fine
        ij = np.clip(np.round(g.project(p3)).astype(int), 0, g.size - 1)
        zb = self.grids[grid]["z_behind"][ij[:, 1], ij[:, 0]]
        return np.where(np.isfinite(zb), np.maximum(0.0, zb - ORDER_TOL_M - p3[:, 2]), 0.0)


def vertical_dirs(joints) -> list:
    """The two verticals an object stands or is held along (unit, camera frame, y down): the camera's and the
    person's (pelvis to neck)."""
    j = np.asarray(joints, np.float64)
    up_person = j[_J["neck"]] - j[_J["pelvis"]]
    camera = np.array([0.0, -1.0, 0.0])
    if abs(up_person[1]) <= 1e-6:
        return [camera, camera]
    up_person = -up_person * np.sign(up_person[1])
    return [camera, up_person / np.linalg.norm(up_person)]


def tilt_deg(rots, up_dirs, turns=None) -> np.ndarray:
    """[N] the angle (degrees) of each rotation's [N, 3, 3] up axis (the template's -y) from the nearer of
    ``up_dirs`` (unit vectors); with ``turns`` [K, 3, 3] (``hoitg.core.bundle.symmetry.tilt_turns``), the least
    over each rotation's look-alike poses r S."""
    rots = np.asarray(rots, np.float64).reshape(-1, 3, 3)
    if turns is not None:
        every = np.einsum("nab,kbc->nkac", rots, turns).reshape(-1, 3, 3)
        return tilt_deg(every, up_dirs).reshape(len(rots), -1).min(1)
    up = -rots[:, :, 1]  # R @ (0, -1, 0)
    cos = np.max([up @ u for u in up_dirs], axis=0)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _hull_edge(om, hm, valid) -> np.ndarray:
    """The object mask's outline points on its convex hull, away from the person and the photo's border."""
    cs, _ = cv2.findContours(om.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cs:
        return np.zeros((0, 2))
    p = np.concatenate([c[:, 0, :] for c in cs]).astype(np.float64)
    if len(p) >= 3:
        hull = cv2.convexHull(p.astype(np.float32))[:, 0, :].astype(np.float64)
        p = p[dist_to_polygon(p, hull) < 1.5]
    near = cv2.dilate((hm | ~valid).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    p = p[~near[p[:, 1].astype(int), p[:, 0].astype(int)]]
    return p[:: max(1, len(p) // 80)] + 0.5


# ------------------------------------------------------------------ search
_COARSE_CACHE: dict = {}


def coarse_mesh(verts: np.ndarray, faces: np.ndarray, max_faces: int = 1500):
    """``_coarse_mesh`` of a template, remembered per template (a catalog has a few dozen)."""
    import hashlib

    key = hashlib.blake2b(np.ascontiguousarray(verts).tobytes() + np.ascontiguousarray(faces).tobytes(),
                          digest_size=16).digest()
    if key not in _COARSE_CACHE:
        if len(_COARSE_CACHE) > 64:
            _COARSE_CACHE.clear()
        _COARSE_CACHE[key] = _coarse_mesh(verts, faces, max_faces)
    return _COARSE_CACHE[key]


def _coarse_mesh(verts: np.ndarray, faces: np.ndarray, max_faces: int = 1500):
    """The template's vertices clustered on a grid (cells a 1/60 of its size, finer until the faces are
    under ``max_faces`` or the grid gets finer than 1/200): the same outline to a fraction of a grid pixel,
    at a fraction of the triangles to fill. Meshes already that small come back as they are."""
    if len(faces) <= max_faces:
        return verts, faces
    size = float(np.ptp(verts, axis=0).max())
    out = (verts, faces)
    for cells in (60, 100, 140, 200)[::-1]:
        q = np.floor((verts - verts.min(0)) / (size / cells)).astype(np.int64)
        _, inverse = np.unique(q, axis=0, return_inverse=True)
        inverse = inverse.ravel()
        f = inverse[faces]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]  # winding kept
        keep = f[np.sort(np.unique(np.sort(f, 1), axis=0, return_index=True)[1])]
        v = np.zeros((inverse.max() + 1, 3))
        np.add.at(v, inverse, verts)
        v /= np.bincount(inverse)[:, None]
        out = (v, keep)
        if len(keep) <= max_faces:
            break
    return out


def _fine_iou(scene: Scene, r, t) -> float:
    """The occlusion-aware IoU of the template's filled silhouette on the fine grid (its clustered mesh)."""
    g = scene.grids["fine"]
    sil = silhouette(scene.sil_v @ r.T + t, scene.sil_f, scene.fine)
    reg = g["region"]
    union = ((sil | g["om"]) & reg).sum()
    return float((sil & g["om"] & reg).sum() / union) if union else 0.0


def _place_depth(scene: Scene, r, t, steps) -> np.ndarray:
    """T moved along its viewing ray to the depth that best meets the contact (else the reference depth)
    and the depth order; all the depths at once (the projection taken as that of the start)."""
    p0 = scene.pts_coarse @ r.T + t
    ray = t / t[2]
    cost = np.zeros(len(steps))
    if scene.contact_sets:
        rr = float(ray @ ray)
        per_set = []
        for cs in scene.contact_sets:  # [k, 3] -> the nearest object point at every depth step
            a = (cs[:, None, :] - p0[None]).reshape(-1, 3)  # |a - dz ray|^2 = |a|^2 - 2 dz a.ray + dz^2 |ray|^2
            aa, ar = (a * a).sum(1), a @ ray
            d2 = aa[None] - 2 * steps[:, None] * ar[None] + (steps ** 2)[:, None] * rr
            per_set.append(np.sqrt(np.maximum(d2.min(1), 0.0)))
        cost += np.maximum(0.0, scene._combine(np.array(per_set)) - CONTACT_TOL_M) * 10
    else:
        cost += np.abs(t[2] + steps * ray[2] - scene.depth_ref) * 0.5
    # the depth order at every step (the projection taken as the start's, the depth moved)
    g = scene.coarse
    ij = np.clip(np.round(g.project(p0)).astype(int), 0, g.size - 1)
    zb = scene.grids["coarse"]["z_behind"][ij[:, 1], ij[:, 0]]
    seen = np.isfinite(zb)
    if seen.any():
        z = p0[seen, 2][None] + steps[:, None] * ray[2]
        cost += 5 * np.maximum(0.0, zb[seen][None] - ORDER_TOL_M - z).sum(1) / len(p0)
    return t + steps[int(np.argmin(cost))] * ray


# the local fit's first step (its trust region in these units: rad, rad, rad, m, m, m): its objective is rough (hull
# outlines, nearest body points), and unscaled steps of 0.5 rad from a pose sent it to another basin at random (a
# 1e-5 change of the start, 18 degrees apart after 10 steps); scaled, it stays the local fit it is meant to be
LOCAL_STEP_SCALE = np.array([0.1, 0.1, 0.1, 0.05, 0.05, 0.05])


def _refine_local(scene: Scene, r0, t0, max_nfev: int):
    """6-DoF least squares from (r0, t0) on the fine grid, with the residuals' analytic Jacobian
    (``_local_terms``); -> (R, T)."""
    px_per_m = float(scene.fine.fx / max(t0[2], 0.2))
    pts = scene.pts[::3]
    lim = np.array([0.6, 0.6, 0.6, 0.4, 0.4, 0.6])
    sol = solve_terms(lambda x: _local_terms(scene, x, r0, t0, pts, px_per_m), 6, loss="soft_l1", f_scale=2.0,
                      max_nfev=max_nfev, bounds=(-lim, lim), x_scale=LOCAL_STEP_SCALE)
    return rotation_from_vector(sol.x[:3]) @ r0, t0 + sol.x[3:]


def _moved(x: np.ndarray, r0, t0, pts: np.ndarray):
    """Points ``pts`` (template frame) at the pose changed by x (rotation change w, translation change d) and
    their derivative: -> (p3 [N, 3], d p3 / d x [N, 3, 6])."""
    r = rotation_from_vector(x[:3]) @ r0
    t = t0 + x[3:]
    p3 = pts @ r.T + t
    return p3, point_jacobian(p3, t, left_jacobian(x[:3]))


def _outline_contact_terms(scene: Scene, p3: np.ndarray, dp: np.ndarray, px_per_m: float):
    """The local fits' residuals (fine grid px) for the object's points p3 and their Jacobian (dp: d p3 / d x): each
    point inside the mask or where the person may hide it, the mask's free outline on the projected outline, the
    touching parts' excess; -> (residuals, Jacobians), lists of arrays."""
    uv = scene.fine.project(p3)
    duv = np.einsum("nab,nbc->nac", scene.fine.project_jacobian(p3), dp)  # [N, 2, 6]
    res, jac = [], []
    g = scene.grids["fine"]["dt_allowed"]
    n = math.sqrt(len(uv))
    res.append(sample_bilinear(g, uv) / n)
    jac.append(np.einsum("na,nac->nc", sample_bilinear_grad(g, uv), duv) / n)
    if len(scene.edge):
        v, j = hull_outline_terms(scene.edge, uv, duv)
        res.append(v)
        jac.append(j)
    if scene.contact_sets:
        dists, grads = [], []
        for cs in scene.contact_sets:
            d2 = pair_sq_dist(cs, p3)
            k, i = np.unravel_index(int(d2.argmin()), d2.shape)
            dk = math.sqrt(float(d2[k, i]))
            dists.append(dk)
            grads.append((p3[i] - cs[k]) / max(dk, 1e-12) @ dp[i])
        dists, grads = np.array(dists), np.array(grads)
        if scene.contact_all:
            c, gc = dists.mean(), grads.mean(0)
        else:
            hands = [k for k, h in enumerate(scene.hand_set) if h]
            parts = [(dists[k], grads[k]) for k, h in enumerate(scene.hand_set) if not h]
            if hands:
                kmin = hands[int(np.argmin(dists[hands]))]
                parts.append((dists[kmin], grads[kmin]))
            c, gc = float(np.mean([v for v, _ in parts])), np.mean([gr for _, gr in parts], 0)
        over = c - CONTACT_TOL_M
        res.append(np.array([max(0.0, over) * px_per_m]))
        jac.append((gc * px_per_m if over > 0 else np.zeros(6))[None])
    return res, jac


def _sunk_terms(scene: Scene, p3: np.ndarray, dp: np.ndarray, offset: float = 0.0):
    """Each point's depth inside the body by its nearest body vertex, less ``offset`` (0 where not deeper), and
    its Jacobian: -> (depth [N], [N, 6])."""
    if scene.near is None:
        return np.zeros(len(p3)), np.zeros((len(p3), 6))
    hit, qi = scene.body_pairs(p3)
    depth = scene.depth_at(p3, hit, qi, offset)
    return depth, depth_behind_jacobian(depth, qi, scene.hn, dp)


def _order_terms(scene: Scene, p3: np.ndarray, dp: np.ndarray):
    """``Scene.order`` of the points and its Jacobian: -> (how far in front [N], [N, 6])."""
    ahead = scene.order(p3)
    return ahead, np.where((ahead > 0)[:, None], -dp[:, 2], 0.0)


def _local_terms(scene: Scene, x: np.ndarray, r0, t0, pts: np.ndarray, px_per_m: float):
    """The local fit's residuals at x (rotation change w, translation change d) and their Jacobian [R, 6]: the
    points inside the mask or where the person may hide it (the allowed pixels' distance map, bilinear), the
    mask's free outline on the projected outline (the hull of the projected points), the touching parts'
    excess, each point's depth inside the body (by its nearest body vertex) and in front of the person where
    the photo shows the person (every third point)."""
    p3, dp = _moved(x, r0, t0, pts)
    res, jac = _outline_contact_terms(scene, p3, dp, px_per_m)
    few, dfew = p3[::3], dp[::3]
    nf = math.sqrt(len(few))
    for (v, j), w in ((_sunk_terms(scene, few, dfew), 2.0), (_order_terms(scene, few, dfew), 1.0)):
        res.append(v * px_per_m / nf * w)
        jac.append(j * px_per_m / nf * w)
    return np.concatenate(res), np.concatenate(jac)


def _rounded(r, t, step: float = 1e-3):
    r = rotation_from_vector(np.round(rotation_vector(r) / step) * step)
    return r, np.round(np.asarray(t, np.float64) / step) * step


def _angle(r1, r2) -> float:
    return float(math.acos(np.clip((np.trace(r1 @ r2.T) - 1) / 2, -1, 1)))


def trust_in_network(iou_network: float) -> float:
    """How far the network's answer is trusted (0..1), from how well it agrees with the object's mask once
    refined locally: in its own distribution (synthetic renders) it agrees at 0.6-0.8 and its pose is the
    best guess; where it is lost (real photos it never saw) it agrees at 0.1-0.4 and the photo decides."""
    return float(np.clip((iou_network - TRUST_FROM) / (TRUST_FULL - TRUST_FROM), 0.0, 1.0))


def contact_penalty(c: float | None, tol: float = CONTACT_TOL_M) -> float:
    """The score's cost of touching parts further than ``tol`` from the object (0 without parts)."""
    return 0.0 if c is None else W_CONTACT * min(1.0, max(0.0, c - tol) / 0.10)


def penetration_penalty(pen: float, tol: float = PENETRATION_TOL_M) -> float:
    return W_PENETRATION * min(1.0, max(0.0, pen - tol) / 0.10)


def network_score(iou: float, trust: float, pen: float, prior: float = 0.0, contact: float | None = None) -> float:
    """The network's candidate: its IoU, the prior toward it, and (as for every candidate) no sinking in and the
    rotation priors (``prior``: ``Scene.prior_penalty``: upright, facing). The contact the photo suggests
    (``contact``, m: the touching parts' distance) is held against it only beyond NETWORK_CONTACT_TOL_M and only as
    far as it is not trusted: trusted, it carries the interaction it predicted; lost (a render-trained network on a
    photo, or a wrong start), a pose that agrees with the mask but lies far from every touching part must not win
    for want of that cost."""
    return (iou + W_NETWORK * trust - penetration_penalty(pen, NETWORK_PENETRATION_TOL_M) - prior
            - (1.0 - trust) * contact_penalty(contact, NETWORK_CONTACT_TOL_M))


def score_pose(scene: Scene, r, t, beat: float | None = None):
    """-> (score, iou, contact m or None, penetration m) of a search candidate (module docstring). ``beat``: a
    score the candidate must exceed to matter; where it cannot even without penetration, the penetration (the
    costly term: 2,000 nearest-vertex queries) is not computed and the score and penetration are None."""
    return _penetrated(scene, r, t, *_unsunk(scene, r, t), beat)


def _unsunk(scene: Scene, r, t):
    """-> (the score without its penetration term, iou, contact m or None): an upper bound of the score (the
    penetration's cost is >= 0, and subtracting it too cannot raise the rounded result)."""
    iou = _fine_iou(scene, r, t)
    c = scene.contact_m(scene.pts @ r.T + t)
    return iou - contact_penalty(c) - scene.prior(r), iou, c


def _penetrated(scene: Scene, r, t, bound, iou, c, beat=None):
    if beat is not None and bound <= beat:
        return None, iou, c, None
    pen = scene.sunk_m(r, t)
    return iou - contact_penalty(c) - penetration_penalty(pen) - scene.prior(r), iou, c, pen


def _best_scored(scene: Scene, cands: list, ks, n: int):
    """-> (the ``n`` best ``(score, k)`` of the candidates ``cands[k]``, k in ``ks``, highest first, ties by k as
    ``sorted(..., reverse=True)`` orders them; {k: score_pose} of those scored). They are scored in the order of
    their upper bound (``_unsunk``); once a bound cannot enter the n best, no later one can, and their
    penetration is never computed."""
    bounds = {k: _unsunk(scene, *cands[k]) for k in ks}
    top, scored = [], {}
    for b, k in sorted(((v[0], k) for k, v in bounds.items()), reverse=True):
        if len(top) >= n and (b, k) < top[-1]:
            break
        scored[k] = _penetrated(scene, *cands[k], *bounds[k])
        top = sorted(top + [(scored[k][0], k)], reverse=True)[:n]
    return top, scored


def rescore(scene: Scene, fit: ObjectFit, r, t):
    """``score_pose`` of ``fit`` moved to (r, t), scored as its kind is (the network's candidate as the network's)."""
    s, iou, c, pen = score_pose(scene, r, t)
    return (network_score(iou, fit.trust, pen, scene.prior(r), c) if fit.source == "network" else s), iou, c, pen


def search_object(name, tmpl_v, tmpl_f, r_net, t_net, om, hm, image_hw, focal, principal, human_v, human_f,
                  joints, contact=None, mode: str = "all", seed: int = 0, landmarks_px=(), local=None,
                  human_shift_cost=None, object_box=None, extra_rotations=(), human_normals=None,
                  front=None) -> ObjectFit | None:
    """The object's R, T from a global search (module docstring); None without an object mask.
    ``human_shift_cost(d) -> how much the person's mask agreement falls with the person moved by d``: where
    the chosen pose still sinks into the body, the person may move a little out of it (``separate``).
    ``human_normals``: the body's vertex normals where the caller has them. ``front``: the template's front where
    its catalog declares one (``hoitg.core.bundle.catalog``; the facing prior)."""
    if om is None or om.sum() < 12:
        return None
    budget = Budget.for_mode(mode)
    j = np.asarray(joints, np.float64)
    if contact is None:
        parts, source = infer_contact(j, om, hm, focal, principal, landmarks_px, object_box), "photo"
    else:
        parts, source = list(contact), "request"
    up_dirs = vertical_dirs(j)
    sym = template_symmetry(tmpl_v, tmpl_f)
    scene = Scene(tmpl_v, tmpl_f, om, hm, image_hw, focal, principal, human_v, human_f, j, parts, seed,
                  contact_all=source == "request", up_dirs=up_dirs, sphere=name in SPHERES, human_normals=human_normals,
                  sym=sym, front=front)
    r_net = np.asarray(r_net, np.float64)
    t_net = np.asarray(t_net, np.float64)
    rots = rotation_hypotheses(name, r_net, up_dirs, budget, seed, extra_rotations, sym)
    g = scene.grids["coarse"]
    # every hypothesis on the mask's ray at the reference depth
    ys, xs = np.nonzero(g["om"])
    u0 = np.array([xs.mean(), ys.mean()]) if len(xs) else np.array([scene.coarse.size / 2] * 2)
    t0 = scene.coarse.ray(u0) * scene.depth_ref
    p3 = np.einsum("hab,pb->hpa", rots, scene.pts_coarse) + t0
    uv = scene.coarse.project(p3)
    sil = _splat(uv, scene.coarse.size)
    shifts, ious = _best_shifts(sil, g["om"], g["region"], scene.coarse.size // 3)
    prior = scene.prior_penalty(rots)
    order = np.argsort(-(ious - prior), kind="stable")[: budget.depth_candidates]
    cands = []
    steps = np.linspace(-0.8, 0.8, 41)
    for h in order:
        uvc = u0 + shifts[h]
        t = scene.coarse.ray(uvc) * scene.depth_ref
        t = _place_depth(scene, rots[h], t, steps)
        cands.append((rots[h], t))
    # ranked by the coarse IoU less the contact's excess (the fine score is for the few refined ones)
    pre = [ious[h] - prior[h] - contact_penalty(scene.contact_m(scene.pts_coarse @ r.T + t))
           for (r, t), h in zip(cands, order)]
    first = sorted(range(len(cands)), key=lambda k: -pre[k])[: budget.fine_candidates]
    cands_scored, scored = _best_scored(scene, cands, first, budget.refine_top)
    # the network's candidate: its answer fitted locally (``local``, see hoitg.core.fit.refine.fit_object), else as
    # it is. How well it agrees with the mask sets the trust in it.
    r_nl, t_nl = local if local is not None else (r_net, t_net)
    iou_nl = _fine_iou(scene, r_nl, t_nl)
    trust = trust_in_network(iou_nl)
    c_nl = scene.contact_m(scene.pts @ r_nl.T + t_nl)
    pen_nl = scene.sunk_m(r_nl, t_nl)
    best = ObjectFit(r_nl, t_nl, network_score(iou_nl, trust, pen_nl, scene.prior(r_nl), c_nl), iou_nl,
                     c_nl, pen_nl, "network", parts, source, len(rots), trust)
    # the search's candidates, each as placed and refined (the local fit trades silhouette for contact). The
    # local fits start from poses rounded to 1 mm / 1 mrad: the answer must not follow float noise of the
    # network's outputs (a non-smooth objective can amplify a 1e-5 change into another optimum)
    contenders = [best]
    for _, k in cands_scored:
        r, t = cands[k]
        for i, (rr, tt) in enumerate(((r, t), _refine_local(scene, *_rounded(r, t), budget.max_nfev))):
            # as placed: scored already; refined: its penetration only where it could still win
            s, iou, c, pen = scored[k] if i == 0 else score_pose(scene, rr, tt, beat=best.score + 1e-9)
            if s is not None:
                contenders.append(ObjectFit(rr, tt, s, iou, c, pen, "search", parts, source, len(rots), trust))
                if s > best.score + 1e-9:
                    best = contenders[-1]
    best = _settled_best(scene, contenders)
    if human_shift_cost is not None:
        best = separate(scene, best, human_shift_cost)
    # of the look-alike poses, the one nearest the network's rotation: near copies of a request give the same R
    r_eq, t_eq = sym.nearest(best.rotation, best.translation, r_net)
    return replace(best, rotation=r_eq, translation=t_eq)


HUMAN_SHIFT_STEPS_M = (0.01, 0.02, 0.03, 0.04, 0.05)
HUMAN_SHIFT_IOU_DROP = 0.01


def separate(scene: Scene, fit: ObjectFit, human_shift_cost) -> ObjectFit:
    """The last, joint step: where the chosen pose still sinks into the body beyond the tolerance, the
    person moves out of the object (opposite to the body's normals at the sunk points, at most 5 cm) by the
    least step that ends it (else the one that lowers it most), as long as the person's mask agreement falls
    by HUMAN_SHIFT_IOU_DROP at most: the person's fit to the photo is a few pixels loose, the object's
    place in it is what the search chose. ``fit.human_shift`` says how far the person moved."""
    if fit.penetration_m <= PENETRATION_TOL_M or scene.near is None:
        return fit
    p3 = scene.pts @ fit.rotation.T + fit.translation
    dense = scene.pts_dense @ fit.rotation.T + fit.translation
    n = _sunk_normal(scene, dense)  # the body's outward normal there
    if n is None or np.linalg.norm(n) < 1e-12:
        return fit
    n = n / np.linalg.norm(n)
    best = None
    for step in HUMAN_SHIFT_STEPS_M:
        d = -n * step  # the person's move; relative to it the object moves by -d
        if human_shift_cost(d) > HUMAN_SHIFT_IOU_DROP:
            break
        pen = float(scene.penetration(dense - d).max())
        if best is None or pen < best[1] - 1e-4:
            best = (d, pen)
        if pen <= PENETRATION_TOL_M:
            break
    if best is None or best[1] >= fit.penetration_m:
        return fit
    d, pen = best
    return replace(fit, contact_m=scene.contact_m(p3 - d), penetration_m=pen, human_shift=d)


def _settled_best(scene: Scene, contenders: list) -> ObjectFit:
    """-> the best of the contenders once settled (``settle``: out of the body), each settled only where it could
    still win: its score with its penetration's cost taken back (what settling can regain at most) above the
    best settled score so far. Choosing after settling compares like with like: a pose that sinks in a
    centimetre more than another loses nothing once pushed out, where choosing first made near ties a coin
    flip on float noise."""
    def regain(f):
        return penetration_penalty(f.penetration_m, NETWORK_PENETRATION_TOL_M if f.source == "network" else
                                   PENETRATION_TOL_M)

    best = None
    for f in sorted(contenders, key=lambda f: -f.score):  # stable: the network's first of equal scores
        if best is not None and f.score + regain(f) <= best.score + 1e-9:
            continue
        f = settle(scene, f)
        if best is None or f.score > best.score + 1e-9:
            best = f
    return best


def settle(scene: Scene, fit: ObjectFit) -> ObjectFit:
    """The chosen pose out of the body where it sinks in: pushed out rigidly (``_push_out``), then what still
    sinks in fitted against the body as a wall (``_wall_fit``); each kept only where the score allows."""
    return _wall_fit(scene, _push_out(scene, fit))


WALL_PX_PER_M = 4.0  # _wall_fit: a sunk sample's depth weighs this many times the fine-grid px it spans there


def _wall_fit(scene: Scene, fit: ObjectFit, max_nfev: int = 12) -> ObjectFit:
    """The chosen pose fitted once more (6 DoF, small) with the body's surface as a wall: its silhouette on the
    mask and the contact as in the local fit, and every one of the object's dense surface samples that lies
    inside the body pushed out (its depth inside, strongly weighted). Kept where it lowers the penetration
    on the dense samples and the selection's score, with the penetration measured on them, does not fall
    (the score decides: a pose out of the body that loses more of the mask than the penetration's cost is not
    taken)."""
    if scene.near is None or fit.penetration_m <= PENETRATION_TOL_M:  # (measured on the dense samples)
        return fit
    dense = scene.pts_dense
    lim = np.array([0.15, 0.15, 0.15, 0.08, 0.08, 0.08])
    # only the samples the bounded move can bring into the body: those near it now
    reach = lim[3:].max() * math.sqrt(3) + lim[:3].max() * scene.radius + 0.02
    near_d, _ = scene.tree_h.query(dense @ fit.rotation.T + fit.translation, distance_upper_bound=reach)
    dense = dense[np.isfinite(near_d)]
    r0, t0 = fit.rotation, np.asarray(fit.translation, np.float64)
    px_per_m = float(scene.fine.fx / max(t0[2], 0.2))
    pts = scene.pts[::3]

    def pose(x):
        return rotation_from_vector(x[:3]) @ r0, t0 + x[3:]

    def terms(x):
        """Silhouette, outline and contact, the depth order (every third point), and each dense sample's depth
        inside the body beyond half the tolerance; with their Jacobian."""
        p3, dp = _moved(x, r0, t0, pts)
        res, jac = _outline_contact_terms(scene, p3, dp, px_per_m)
        nf = math.sqrt(len(p3[::3]))
        v, j = _order_terms(scene, p3[::3], dp[::3])
        res.append(v * px_per_m / nf)
        jac.append(j * px_per_m / nf)
        v, j = _sunk_terms(scene, *_moved(x, r0, t0, dense), 0.5 * PENETRATION_TOL_M)
        res.append(v * px_per_m * WALL_PX_PER_M)
        jac.append(j * px_per_m * WALL_PX_PER_M)
        return np.concatenate(res), np.concatenate(jac)

    sol = solve_terms(terms, 6, loss="linear", max_nfev=max_nfev, bounds=(-lim, lim))
    r, t = pose(sol.x)
    s, iou, c, pen = rescore(scene, fit, r, t)
    if pen >= fit.penetration_m or s < fit.score:
        return fit
    return replace(fit, rotation=r, translation=t, score=s, iou=iou, contact_m=c, penetration_m=pen)


def _push_out(scene: Scene, fit: ObjectFit, steps: int = 6, limit_m: float = 0.08) -> ObjectFit:
    """The chosen pose moved (rigidly, at most ``limit_m``) out of the body where it sinks in beyond the
    tolerance: each step by the mean of the sunk points' depths along the body's normals there; or along its
    viewing ray. Kept where it lowers the penetration and the selection's score falls by 0.02 at most."""
    if fit.penetration_m <= PENETRATION_TOL_M or scene.near is None:
        return fit
    pts = scene.pts
    t0 = np.asarray(fit.translation, np.float64)
    t = t0.copy()
    for _ in range(steps):
        push = _sunk_normal(scene, pts @ fit.rotation.T + t)
        if push is None:
            break
        push = push * 2
        t = t + push * min(1.0, 0.03 / max(float(np.linalg.norm(push)), 1e-9))
        if np.linalg.norm(t - t0) > limit_m:
            t = t0 + (t - t0) * limit_m / np.linalg.norm(t - t0)
            break
    # or moved along its viewing ray only (its outline stays): the nearest depth where it no longer sinks in
    # (the depth steps' penetrations in two queries of the body's tree, the nearest six first: the same pairs as
    # one query a step, and the same first step out)
    ray = t0 / t0[2]
    dzs = np.array(sorted(np.arange(-0.15, 0.151, 0.01), key=abs)[1:])
    p0 = pts @ fit.rotation.T + t0
    t_ray = None
    for chunk in (dzs[:6], dzs[6:]):  # the nearest depths first: most poses come out within 3 cm
        pen = scene.penetration((p0[None] + chunk[:, None, None] * ray).reshape(-1, 3)).reshape(len(chunk), -1)
        out = np.nonzero(pen.max(1) <= PENETRATION_TOL_M)[0]
        if len(out):
            t_ray = t0 + chunk[out[0]] * ray
            break
    best = None
    for cand in (t, t_ray):
        if cand is None:
            continue
        s, iou, c, pen = rescore(scene, fit, fit.rotation, cand)
        if pen < fit.penetration_m and s >= fit.score - 0.02 and (best is None or s > best[0]):
            best = (s, iou, c, pen, cand)
    if best is None:
        return fit
    s, iou, c, pen, t = best
    return replace(fit, translation=t, score=s, iou=iou, contact_m=c, penetration_m=pen)


def _sunk_normal(scene: Scene, p3: np.ndarray) -> np.ndarray | None:
    """The body's outward normals at the object points sunk into it (beyond 2 mm), weighted by how deep
    and averaged; None where none is."""
    if scene.near is None:
        return None
    hit, qi = scene.body_pairs(p3)  # a sunk point's pair is its nearest body vertex (within 15 cm: it is sunk)
    depth = scene.depth_at(p3, hit, qi)
    sunk = depth > 0.002
    if not sunk.any():
        return None
    return (scene.hn[qi[sunk]] * depth[sunk, None]).mean(0)
