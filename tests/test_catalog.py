"""The object catalog: BEHAVE order, keypoints, adjacency, _info.json round trip."""
import json
import subprocess
import sys

import numpy as np
import pytest

from hoitg.core.bundle.catalog import BEHAVE_OBJECTS, Catalog, UnknownObjectError, keypoint_adjacency, load_catalog


def test_default_catalog_is_behave_in_order_with_64_keypoints():
    cat = load_catalog()
    assert cat.names == BEHAVE_OBJECTS
    for o in cat.objects:
        assert o.keypoints.shape == (64, 3)
        # centred on the keypoints, so rigid and similarity T agree
        assert np.allclose(o.keypoints.mean(0), 0, atol=1e-9)


def test_sizes_are_roughly_real():
    cat = load_catalog()
    assert cat["yogaball"].extents == pytest.approx([0.65, 0.65, 0.65], abs=0.01)
    chair = cat["chairwood"]
    assert 0.8 < chair.extents[1] < 1.1  # seat, legs and back: about 90 cm tall
    assert 0.2 < cat["basketball"].extents[0] < 0.3


def test_adjacency_rows_sum_to_one_with_ten_neighbours(rng):
    kps = rng.normal(size=(64, 3))
    a = keypoint_adjacency(kps)
    assert np.allclose(a.sum(1), 1.0)
    assert ((a > 0).sum(1) == 10).all()
    assert (np.diag(a) == 0).all()
    # the nonzeros are each point's 10 nearest neighbours, nearer ones weigh more
    d = np.linalg.norm(kps[:, None] - kps[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    nn = np.argsort(d[0])[:10]
    assert set(np.nonzero(a[0])[0]) == set(nn)
    assert a[0, nn[0]] >= a[0, nn[-1]]


def test_info_json_round_trip_is_identical(tmp_path):
    cat = load_catalog()
    small = Catalog(cat.objects[:3])
    small.save(tmp_path / "a")
    back = Catalog.load(tmp_path / "a")
    back.save(tmp_path / "b")
    a = json.loads((tmp_path / "a" / "_info.json").read_text())
    b = json.loads((tmp_path / "b" / "_info.json").read_text())
    assert a == b and list(a) == cat.names[:3]
    for o, p in zip(small.objects, back.objects):
        assert np.allclose(o.vertices, p.vertices, atol=1e-6) and (o.faces == p.faces).all()
        assert np.array_equal(o.keypoints, p.keypoints) and np.array_equal(o.graph, p.graph)


def test_the_chairs_declare_their_front_away_from_the_back_and_it_round_trips(tmp_path):
    """The shipped chairs' "front" (the way a sitter faces) points away from the back: the template's top (the
    backrest, y down) lies at the other end of the seat; the procedural builder makes the same; saved and loaded
    it stays; objects without a sitting side declare none; a malformed one is a CatalogError naming the entry."""
    from hoitg.core.bundle.catalog import CatalogError
    from hoitg.model.data.procedural_objects import build_object

    cat = load_catalog()
    for name in ("chairblack", "chairwood"):
        o = cat[name]
        assert o.front is not None and np.isclose(np.linalg.norm(o.front), 1.0)
        v = o.vertices
        top = v[v[:, 1] < v[:, 1].min() + 0.1]  # the backrest's upper part
        seat_mid = (v[:, 2].min() + v[:, 2].max()) / 2
        assert (top[:, 2] - seat_mid) @ np.ones(len(top)) * o.front[2] < 0  # the back behind, the front ahead
        assert np.array_equal(build_object(name).front, o.front)
    assert all(o.front is None for o in cat.objects if not o.name.startswith("chair"))
    Catalog([cat["chairwood"], cat["stool"]]).save(tmp_path)
    back = Catalog.load(tmp_path)
    assert np.array_equal(back["chairwood"].front, cat["chairwood"].front) and back["stool"].front is None
    info = json.loads((tmp_path / "_info.json").read_text())
    info["stool"]["front"] = [0, 0, 0]
    (tmp_path / "_info.json").write_text(json.dumps(info))
    with pytest.raises(CatalogError, match="'stool'.*'front' must be a non-zero"):
        Catalog.load(tmp_path)


def test_reference_style_info_without_graph_and_with_foreign_paths(tmp_path):
    cat = load_catalog()
    o = cat["boxsmall"]
    Catalog([o]).save(tmp_path)
    info = json.loads((tmp_path / "_info.json").read_text())
    info["boxsmall"]["path"] = "/data/behave/objects/boxsmall/boxsmall.obj"  # the authors' machine
    del info["boxsmall"]["graph"]
    (tmp_path / "_info.json").write_text(json.dumps(info))
    back = Catalog.load(tmp_path)
    assert np.allclose(back["boxsmall"].graph, keypoint_adjacency(o.keypoints))


def test_lookup_by_name_and_id_and_unknown_names_listed():
    cat = load_catalog()
    assert cat.index("chairblack") == 7 and cat.index(7) == 7 and cat.index("7") == 7
    with pytest.raises(UnknownObjectError) as e:
        cat.index("sofa")
    assert "yogamat" in str(e.value) and "sofa" in str(e.value)
    with pytest.raises(UnknownObjectError):
        cat.index(20)


def test_cli_objects_json():
    out = subprocess.run([sys.executable, "-m", "hoitg.cli", "objects", "--json"], capture_output=True, text=True,
                         check=True)
    rows = json.loads(out.stdout)["objects"]
    assert [r["name"] for r in rows] == BEHAVE_OBJECTS
    assert all(r["keypoints"] == 64 for r in rows)
