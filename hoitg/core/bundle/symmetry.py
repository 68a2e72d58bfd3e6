"""An object template's rotational symmetries, found from its surface: the rotations about its centre that map it
onto itself (a box turned over, a table turned a quarter, a bin turned any angle about its axis, a ball any way).

Two poses that differ by such a rotation look alike from every side, so the object search tries one of them only,
the upright prior asks whether any of them stands, the answer's rotation is the one of them nearest the network's
(the same request and its near copies give the same R, not its turned twin), and the evaluation's rotation error
is the least over them. Torch-free.

Found, not declared by hand: a user's catalog (BEHAVE's or InterCap's templates) gets them too; a catalog entry
may declare its own instead (``"symmetry"`` in ``_info.json``, ``parse_declared``: "none" where a near-symmetric
object's orientation matters). A rotation counts
where the template's surface samples, turned, lie no farther from the surface (20 times as many other samples of it) than
unturned ones do, within SYMMETRY_TOL of the template's diameter on average and SYMMETRY_MAX_TOL at the farthest: tight enough that a keyboard's keys or a suitcase's
handle break it. Candidates: half and quarter turns about the template's own x, y and z axes (catalog templates
stand along y), and any turn about one of them (several odd angles must all hold) or about every axis (a sphere).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hoitg.core.common.geometry import axis_angle_to_matrix
from hoitg.core.common.work_grid import surface_samples

SYMMETRY_TOL = 0.005  # of the diameter: how much farther the turned samples lie from the surface, on average
SYMMETRY_MAX_TOL = 0.015  # ... and at the farthest (a suitcase's handle turned under it: 2%)
_ODD_ANGLES = (37.0, 101.0, 163.0, 229.0)  # degrees: a turn about an axis by all of these holds -> any turn does
_AXES = np.eye(3)


def axis_rotation(axis, degrees: float) -> np.ndarray:
    """The turn by ``degrees`` about ``axis`` (any length)."""
    a = np.asarray(axis, np.float64)
    return axis_angle_to_matrix(a / np.linalg.norm(a) * math.radians(degrees))


@dataclass(frozen=True)
class Symmetry:
    """``rotations`` [G, 3, 3]: the finite part (the identity first), each about ``centre`` (v -> S (v - c) + c);
    ``axis``: an axis (template frame, unit) about which any turn maps the template onto itself, or None;
    ``sphere``: any rotation does."""

    centre: np.ndarray
    rotations: np.ndarray = field(default_factory=lambda: np.eye(3)[None])
    axis: np.ndarray | None = None
    sphere: bool = False

    @property
    def trivial(self) -> bool:
        return len(self.rotations) == 1 and self.axis is None and not self.sphere

    def with_turns(self, turns: int) -> np.ndarray:
        """[K, 3, 3]: the finite rotations, and with an axis of any turn, each followed by ``turns`` even turns
        about it."""
        if self.axis is None:
            return self.rotations
        return np.concatenate([self.rotations @ axis_rotation(self.axis, 360.0 * k / turns) for k in range(turns)])

    def equivalents(self, r: np.ndarray, t: np.ndarray, turns: int = 72):
        """The poses (R [N, 3, 3], T [N, 3]) that put the template where (r, t) puts it: r S, t + r (c - S c)."""
        s = self.with_turns(turns)
        rr = np.einsum("ab,nbc->nac", np.asarray(r, np.float64), s)
        tt = np.asarray(t, np.float64) + (self.centre - np.einsum("nab,b->na", s, self.centre)) @ np.asarray(r).T
        return rr, tt

    def nearest(self, r: np.ndarray, t: np.ndarray, r_ref: np.ndarray):
        """Of (r, t) and its equivalents, the one whose rotation is nearest ``r_ref`` (ties: the first); a sphere
        keeps (r, t)."""
        if self.trivial or self.sphere:
            return np.asarray(r, np.float64), np.asarray(t, np.float64)
        rr, tt = self.equivalents(r, t)
        cos = (np.einsum("nab,ab->n", rr, np.asarray(r_ref, np.float64)) - 1) / 2
        k = int(np.argmax(np.round(cos, 9)))
        return rr[k], tt[k]

    def angle_deg(self, r_a: np.ndarray, r_b: np.ndarray) -> float:
        """The least rotation angle between r_a and any equivalent of r_b (degrees); 0 for a sphere."""
        if self.sphere:
            return 0.0
        rr, _ = self.equivalents(r_b, np.zeros(3), turns=360)
        cos = (np.einsum("nab,ab->n", rr, np.asarray(r_a, np.float64)) - 1) / 2
        return float(np.degrees(np.arccos(np.clip(cos.max(), -1.0, 1.0))))


def find_symmetry(vertices: np.ndarray, faces: np.ndarray, n: int = 1500, seed: int = 0) -> Symmetry:
    """The template's symmetries (see the module's docstring)."""
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    centre = _centroid(v, f)
    if len(f) == 0 or not _areas(v, f).sum() > 0:
        return Symmetry(centre)
    rng = np.random.default_rng(seed)  # the sphere test's axes
    ref, q = surface_samples(v, f, 20 * n, seed) - centre, surface_samples(v, f, n, seed + 1) - centre
    tree = cKDTree(ref)
    diam = float(np.linalg.norm(ref, axis=1).max() * 2) or 1.0
    # the samples' own spacing: how far unturned samples lie from the reference ones
    base = tree.query(q)[0]
    base_mean, base_max = float(base.mean()), float(base.max())

    bound = base_max + SYMMETRY_MAX_TOL * diam

    def holds(rot) -> bool:
        # a sample beyond the bound fails the rotation (the farthest test): the search stops at the bound, and a
        # few samples first, so that a rotation far off costs little
        turned = q @ np.asarray(rot).T
        if not np.isfinite(tree.query(turned[:100], distance_upper_bound=bound)[0]).all():
            return False
        d = tree.query(turned, distance_upper_bound=bound)[0]
        return bool(np.isfinite(d).all()) and float(d.mean()) < base_mean + SYMMETRY_TOL * diam

    if all(holds(axis_rotation(rng.normal(size=3), ang)) for ang in _ODD_ANGLES):
        return Symmetry(centre, sphere=True)
    axis = next((ax for ax in _AXES if all(holds(axis_rotation(ax, ang)) for ang in _ODD_ANGLES)), None)
    # about an axis of any turn, only the half turns that turn it over remain to find (a cylinder's ends alike)
    cands = [(ax, 180.0) for ax in _AXES if abs(ax @ axis) < 0.5] if axis is not None else \
        [(ax, ang) for ax in _AXES for ang in (180.0, 90.0)]
    found = [axis_rotation(ax, ang) for ax, ang in cands if holds(axis_rotation(ax, ang))]
    return Symmetry(centre, _closure(found), axis)


def _closure(gens: list) -> np.ndarray:
    """The finite group the rotations ``gens`` generate (the identity first)."""
    group = [np.eye(3)]
    frontier = list(gens)
    while frontier and len(group) < 48:
        g = frontier.pop()
        if any(np.allclose(g, h, atol=1e-6) for h in group):
            continue
        group.append(g)
        frontier.extend(g @ h for h in group)
        frontier.extend(h @ g for h in group)
    return np.stack(group)


_CACHE: dict = {}


def template_symmetry(vertices: np.ndarray, faces: np.ndarray) -> Symmetry:
    """The template's symmetry: the one its catalog declares (``declare``), else ``find_symmetry``'s, found once
    per process (the key: its vertices' and faces' bytes)."""
    key = _key(vertices, faces)
    if key not in _CACHE:
        _CACHE[key] = find_symmetry(vertices, faces)
    return _CACHE[key]


def stabiliser(sym: Symmetry, up=(0.0, -1.0, 0.0)) -> int:
    """How many of the finite rotations keep ``up`` (template frame) where it is: the turns about it that the
    template allows (1 for none; a box 2, a square table 4)."""
    u = np.asarray(up, np.float64)
    return int(sum(np.allclose(s @ u, u, atol=1e-6) for s in sym.rotations))


def tilt_turns(sym: Symmetry, turns: int = 12) -> np.ndarray:
    """[K, 3, 3]: rotations S whose r S's up axis covers every direction an equivalent of r's can point (for the
    upright prior's least tilt): the finite ones, and with an axis of any turn, ``turns`` of those too."""
    return sym.with_turns(turns)


def parse_declared(value, vertices: np.ndarray, faces: np.ndarray) -> Symmetry:
    """A catalog entry's ``"symmetry"`` -> Symmetry: ``"none"``, ``"sphere"``, or ``{"turns": [[axis, degrees],
    ...], "axis": [x, y, z] (any turn about it; optional), "centre": [x, y, z] (optional: the surface's centroid)}``
    (the template frame; the group the turns generate). ValueError saying what is wrong."""
    centre = _centroid(vertices, faces)
    if value in ("none", None):
        return Symmetry(centre)
    if value == "sphere":
        return Symmetry(centre, sphere=True)
    if not isinstance(value, dict) or not set(value) <= {"turns", "axis", "centre"}:
        raise ValueError('"symmetry" must be "none", "sphere" or {"turns": [[axis, degrees], ...], "axis": [x, y, z], '
                         f'"centre": [x, y, z]}}, not {value!r}')
    try:
        turns = [axis_rotation(np.asarray(ax, np.float64).reshape(3), float(deg)) for ax, deg in value.get("turns", [])]
        axis = value.get("axis")
        axis = None if axis is None else np.asarray(axis, np.float64).reshape(3)
        if "centre" in value:
            centre = np.asarray(value["centre"], np.float64).reshape(3)
    except (TypeError, ValueError) as e:
        raise ValueError(f'"symmetry": {e} (a turn is [[x, y, z], degrees]; axis and centre are [x, y, z])') from None
    if axis is not None:
        if not np.isfinite(axis).all() or np.linalg.norm(axis) < 1e-9:
            raise ValueError('"symmetry": "axis" must be a nonzero [x, y, z]')
        axis = axis / np.linalg.norm(axis)
    group = _closure(turns)
    if len(group) >= 48:
        raise ValueError('"symmetry": the turns generate more than 48 rotations (not a finite group of a solid); '
                         'use "sphere" or an "axis"')
    return Symmetry(centre, group, axis)


def to_declared(sym: Symmetry):
    """The catalog entry's ``"symmetry"`` that ``parse_declared`` reads back as ``sym``."""
    if sym.sphere:
        return "sphere"
    if sym.trivial:
        return "none"
    from scipy.spatial.transform import Rotation

    turns = []
    for s in sym.rotations[1:]:
        rv = Rotation.from_matrix(s).as_rotvec()
        turns.append([(rv / np.linalg.norm(rv)).round(9).tolist(), round(float(np.degrees(np.linalg.norm(rv))), 6)])
    out = {"turns": turns, "centre": np.asarray(sym.centre).round(9).tolist()}
    if sym.axis is not None:
        out["axis"] = np.asarray(sym.axis).round(9).tolist()
    return out


def declare(vertices: np.ndarray, faces: np.ndarray, sym: Symmetry) -> None:
    """Use ``sym`` for this template (a catalog that declares it) instead of finding it."""
    _CACHE[_key(vertices, faces)] = sym


def _areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    tri = v[f]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def _centroid(vertices, faces) -> np.ndarray:
    """The surface's area-weighted centroid (the vertices' mean for a surface without area)."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    area = _areas(v, f)
    if not len(f) or not area.sum() > 0:
        return v.mean(0) if len(v) else np.zeros(3)
    return (area[:, None] * v[f].mean(1)).sum(0) / area.sum()


def _key(vertices, faces) -> bytes:
    import hashlib

    v, f = np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64)
    return hashlib.blake2b(v.tobytes() + b"|" + f.tobytes(), digest_size=16).digest()
