"""The shipped procedural catalog: the 20 BEHAVE categories from trimesh primitives.

Each object is built at roughly the real object's size, in the camera-style object
frame (x right, y down: the object's up is -y, z away from the viewer), centred on its
64 keypoints (farthest-point samples of the surface), so a rigid fit's translation is
the keypoint centroid. Rebuild with ``python -m hoitg.model.data.procedural_objects``.
Needs only numpy and trimesh.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

from hoitg.core.bundle.catalog import (
    BEHAVE_OBJECTS, NUM_KEYPOINTS, Catalog, ObjectTemplate, default_catalog_dir,
    farthest_point_sampling, keypoint_adjacency,
)


def _box(w, h, d, at=(0, 0, 0)):
    """Box of width (x) w, height h, depth (z) d, whose centre is at (x, height y-up, z)."""
    m = trimesh.creation.box(extents=(w, h, d))
    m.apply_translation(at)
    return m


def _cyl(r, h, at=(0, 0, 0), axis="y", sections=24):
    m = trimesh.creation.cylinder(radius=r, height=h, sections=sections)  # along z
    if axis == "y":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
    elif axis == "x":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (0, 1, 0)))
    m.apply_translation(at)
    return m


def _sphere(r, at=(0, 0, 0)):
    m = trimesh.creation.icosphere(subdivisions=3, radius=r)
    m.apply_translation(at)
    return m


def _legs4(w, d, h, r, inset=0.03):
    return [_cyl(r, h, (sx * (w / 2 - inset), h / 2, sz * (d / 2 - inset))) for sx in (-1, 1) for sz in (-1, 1)]


def _chairwood():
    seat_h = 0.45
    parts = [_box(0.42, 0.03, 0.42, (0, seat_h, 0))] + _legs4(0.42, 0.42, seat_h, 0.015)
    parts += [_cyl(0.015, 0.45, (sx * 0.18, seat_h + 0.225, 0.18)) for sx in (-1, 1)]
    parts.append(_box(0.40, 0.15, 0.02, (0, seat_h + 0.36, 0.19)))
    return parts


def _chairblack():
    seat_h = 0.48
    parts = [_box(0.50, 0.08, 0.48, (0, seat_h, 0)), _box(0.46, 0.55, 0.06, (0, seat_h + 0.33, 0.24)),
             _cyl(0.03, seat_h - 0.1, (0, (seat_h - 0.1) / 2 + 0.06, 0))]
    for a in np.linspace(0, 2 * np.pi, 5, endpoint=False):
        leg = _box(0.3, 0.03, 0.04, (0.15, 0.05, 0))
        leg.apply_transform(trimesh.transformations.rotation_matrix(a, (0, 1, 0)))
        parts.append(leg)
    return parts


def _builders():
    return {
        "backpack": lambda: [_box(0.32, 0.45, 0.16, (0, 0.225, 0)), _box(0.24, 0.2, 0.06, (0, 0.14, -0.11))],
        "basketball": lambda: [_sphere(0.12, (0, 0.12, 0))],
        "boxlarge": lambda: [_box(0.60, 0.45, 0.45, (0, 0.225, 0))],
        "boxlong": lambda: [_box(0.22, 0.80, 0.22, (0, 0.40, 0))],
        "boxmedium": lambda: [_box(0.45, 0.30, 0.32, (0, 0.15, 0))],
        "boxsmall": lambda: [_box(0.30, 0.24, 0.22, (0, 0.12, 0))],
        "boxtiny": lambda: [_box(0.20, 0.14, 0.12, (0, 0.07, 0))],
        "chairblack": _chairblack,
        "chairwood": _chairwood,
        "keyboard": lambda: [_box(0.45, 0.03, 0.15, (0, 0.015, 0))],
        "monitor": lambda: [_box(0.56, 0.34, 0.03, (0, 0.30, 0)), _box(0.05, 0.14, 0.03, (0, 0.07, 0.02)),
                            _box(0.22, 0.015, 0.18, (0, 0.0075, 0.02))],
        "plasticcontainer": lambda: [_box(0.55, 0.32, 0.40, (0, 0.16, 0))],
        "stool": lambda: [_cyl(0.17, 0.04, (0, 0.45, 0), sections=32)]
        + [_cyl(0.015, 0.45, (0.13 * np.cos(a), 0.225, 0.13 * np.sin(a))) for a in np.linspace(0, 2 * np.pi, 3, endpoint=False)],
        "suitcase": lambda: [_box(0.42, 0.62, 0.24, (0, 0.31, 0)), _box(0.14, 0.03, 0.03, (0, 0.64, 0))],
        "tablesmall": lambda: [_box(0.60, 0.03, 0.40, (0, 0.45, 0))] + _legs4(0.60, 0.40, 0.45, 0.02),
        "tablesquare": lambda: [_box(0.60, 0.03, 0.60, (0, 0.50, 0))] + _legs4(0.60, 0.60, 0.50, 0.025),
        "toolbox": lambda: [_box(0.45, 0.20, 0.22, (0, 0.10, 0)), _box(0.30, 0.03, 0.03, (0, 0.26, 0)),
                            _box(0.03, 0.06, 0.03, (-0.14, 0.22, 0)), _box(0.03, 0.06, 0.03, (0.14, 0.22, 0))],
        "trashbin": lambda: [_cyl(0.15, 0.40, (0, 0.20, 0), sections=32)],
        "yogaball": lambda: [_sphere(0.325, (0, 0.325, 0))],
        "yogamat": lambda: [_cyl(0.07, 0.61, (0, 0.07, 0), axis="x", sections=24)],
    }


# the way a person sitting on it faces (object frame; the back is at -z): the catalog's "front"
FRONTS = {"chairblack": (0.0, 0.0, 1.0), "chairwood": (0.0, 0.0, 1.0)}


def build_object(name: str, seed: int = 0, n_samples: int = 6000) -> ObjectTemplate:
    mesh = trimesh.util.concatenate(_builders()[name]())
    # even vertex density (the object-vertex loss and the Chamfer samples use vertices)
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=0.08)
    mesh = trimesh.Trimesh(v, f, process=False)
    # y-up construction -> y-down object frame (rotate 180 degrees about x)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi, (1, 0, 0)))
    pts, _ = trimesh.sample.sample_surface(mesh, n_samples, seed=seed)
    kps = pts[farthest_point_sampling(pts, NUM_KEYPOINTS)]
    centre = kps.mean(0)
    verts = np.asarray(mesh.vertices) - centre
    kps = kps - centre
    front = np.asarray(FRONTS[name], np.float64) if name in FRONTS else None
    return ObjectTemplate(name, verts, np.asarray(mesh.faces), kps, keypoint_adjacency(kps), f"{name}.obj", front=front)


def build_catalog(seed: int = 0) -> Catalog:
    return Catalog([build_object(n, seed) for n in BEHAVE_OBJECTS])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=default_catalog_dir())
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    path = build_catalog(args.seed).save(args.out)
    print(f"wrote {len(BEHAVE_OBJECTS)} objects to {path}")


if __name__ == "__main__":
    main()
