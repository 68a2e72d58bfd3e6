"""Templates' rotational symmetries found from their surfaces (hoitg.core.bundle.symmetry), on made-up meshes whose
symmetries are known: a box with three different sides, a cube, a cylinder, a ball, a box with a handle on top,
a box with a lump off its centre."""
import numpy as np
import trimesh

from hoitg.core.bundle.symmetry import axis_rotation, find_symmetry


def _mesh(m):
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces)


def _union(*parts):
    return _mesh(trimesh.util.concatenate(parts))


def test_the_symmetries_of_known_shapes_are_found():
    box = find_symmetry(*_mesh(trimesh.creation.box((0.5, 0.3, 0.2))))
    assert len(box.rotations) == 4 and box.axis is None and not box.sphere  # the three half turns
    assert find_symmetry(*_mesh(trimesh.creation.box((0.4, 0.4, 0.4)))).rotations.shape == (24, 3, 3)  # a cube's
    # a cylinder standing along y: any turn about y, and turned over
    cyl = trimesh.creation.cylinder(0.15, 0.4, sections=64)
    cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    c = find_symmetry(*_mesh(cyl))
    assert c.axis is not None and abs(abs(c.axis[1]) - 1) < 1e-9 and not c.sphere
    assert find_symmetry(*_mesh(trimesh.creation.icosphere(3, 0.3))).sphere
    # a suitcase: a handle on top leaves the half turn about the vertical only
    case = _union(trimesh.creation.box((0.42, 0.6, 0.24)),
                  trimesh.creation.box((0.12, 0.04, 0.03), trimesh.transformations.translation_matrix([0, 0.32, 0])))
    s = find_symmetry(*case)
    assert len(s.rotations) == 2 and np.allclose(s.rotations[1], axis_rotation([0, 1, 0], 180), atol=1e-9)
    lump = _union(trimesh.creation.box((0.5, 0.3, 0.2)),
                  trimesh.creation.box((0.08, 0.08, 0.08), trimesh.transformations.translation_matrix([0.2, 0.15, 0.1])))
    assert find_symmetry(*lump).trivial


def test_look_alike_poses_are_no_rotation_error_and_the_nearest_is_kept():
    v, f = _mesh(trimesh.creation.box((0.5, 0.3, 0.2), trimesh.transformations.translation_matrix([0.05, 0, 0])))
    sym = find_symmetry(v, f)
    r = axis_rotation([0.3, 1.0, 0.2], 40)
    t = np.array([0.1, 0.2, 2.0])
    flipped = r @ axis_rotation([1, 0, 0], 180)
    assert sym.angle_deg(flipped, r) < 1e-6 and abs(sym.angle_deg(axis_rotation([0, 1, 0], 30) @ r, r) - 30) < 1e-6
    # the equivalents put the (off-centre) box where (r, t) puts it
    rr, tt = sym.equivalents(r, t)
    for a, b in zip(rr, tt):
        np.testing.assert_allclose(np.sort(v @ a.T + b, axis=0), np.sort(v @ r.T + t, axis=0), atol=1e-9)
    r2, t2 = sym.nearest(r, t, flipped @ axis_rotation([0, 0, 1], 3))
    np.testing.assert_allclose(r2, flipped, atol=1e-9)
    np.testing.assert_allclose((v @ r2.T + t2).mean(0), (v @ r.T + t).mean(0), atol=1e-9)  # the same place


def test_a_catalog_may_declare_a_templates_symmetry_instead(tmp_path):
    """An ``_info.json`` entry's ``"symmetry"`` replaces the one found (a near-symmetric object whose orientation
    matters declares "none"); Catalog.save writes it back; a malformed one is refused naming the object."""
    import json

    import pytest

    from hoitg.core.bundle.catalog import Catalog, CatalogError, ObjectTemplate, keypoint_adjacency
    from hoitg.core.bundle.symmetry import template_symmetry

    def template(name, extents, shift):
        v, f = _mesh(trimesh.creation.box(extents, trimesh.transformations.translation_matrix(shift)))
        kps = np.random.default_rng(0).normal(0, 0.1, (64, 3))
        return ObjectTemplate(name, v, f, kps, keypoint_adjacency(kps))

    a, b = template("crate", (0.5, 0.3, 0.2), [0, 0, 0]), template("plank", (0.9, 0.05, 0.3), [0.01, 0, 0])
    folder = Catalog([a, b]).save(tmp_path / "cat")
    info = json.loads((folder / "_info.json").read_text())
    info["crate"]["symmetry"] = "none"
    info["plank"]["symmetry"] = {"turns": [[[0, 1, 0], 180]]}
    (folder / "_info.json").write_text(json.dumps(info))
    cat = Catalog.load(folder)
    assert template_symmetry(cat["crate"].vertices, cat["crate"].faces).trivial  # found: 4 rotations
    assert len(find_symmetry(cat["crate"].vertices, cat["crate"].faces).rotations) == 4
    plank = template_symmetry(cat["plank"].vertices, cat["plank"].faces)
    assert len(plank.rotations) == 2 and np.allclose(plank.rotations[1], axis_rotation([0, 1, 0], 180), atol=1e-9)
    # written back as declared, read back the same
    again = Catalog.load(cat.save(tmp_path / "again"))
    assert np.allclose(again["plank"].symmetry.rotations, plank.rotations, atol=1e-9)
    assert np.allclose(again["plank"].symmetry.centre, plank.centre, atol=1e-9)
    info["plank"]["symmetry"] = {"turns": [[[0, 1], 180]]}
    (folder / "_info.json").write_text(json.dumps(info))
    with pytest.raises(CatalogError, match="'plank'.*symmetry"):
        Catalog.load(folder)
