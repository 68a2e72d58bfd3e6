"""The mesh hierarchy full -> 1723 -> 431: sizes, sampling rows, round-trip error."""
import numpy as np
import torch

from hoitg.model.network.mesh_hierarchy import SparseRows, build_hierarchy, hierarchy_for, normalized_adjacency


def test_levels_and_rows(anny):
    h = hierarchy_for(anny)
    assert h.sizes == [13718, 1723, 431]
    for rows in h.down + h.up:
        assert np.allclose(rows.weights.sum(1), 1.0, atol=1e-5)
        assert (rows.weights >= 0).all()
    assert np.allclose(h.adjacency_431.sum(1), 1.0, atol=1e-5)
    assert (np.diag(h.adjacency_431) > 0).all()  # self-loops


def test_round_trip_error_on_posed_meshes_is_what_the_docs_say(anny):
    """docs/BODY_MODELS.md: mean 6.0 mm on 20 posed random bodies (seed 0)."""
    h = hierarchy_for(anny)
    torch.manual_seed(0)
    with torch.no_grad():
        v = anny(torch.randn(20, 10), torch.randn(20, 52, 3) * 0.3)["vertices"].numpy()
    err_mm = np.linalg.norm(h.round_trip(v) - v, axis=-1).mean() * 1000
    assert 4.0 < err_mm < 8.0


def test_sparse_rows_match_dense(rng):
    m = rng.random((7, 9)) * (rng.random((7, 9)) > 0.6)
    m[:, 0] += 0.1
    rows = SparseRows.from_dense(m)
    x = rng.normal(size=(2, 9, 3))
    assert np.allclose(rows.apply(x), np.einsum("nm,bmc->bnc", m, x))
    assert np.allclose(rows.to_dense(), m)


def test_build_on_a_sphere_gives_exact_counts():
    from hoitg.model.body.lbs import uv_sphere

    v, f = uv_sphere(6890)
    h = build_hierarchy(v, f)
    assert h.sizes == [6890, 1723, 431]
    # a sphere survives the round trip within a few mm (radius 0.5 m; the chords of 431 vertices cut inside)
    assert np.linalg.norm(h.round_trip(v) - v, axis=-1).mean() < 0.008


def test_adjacency_of_a_triangle():
    a = normalized_adjacency(np.array([[0, 1, 2]]), 4)
    assert np.allclose(a[0], [1 / 3, 1 / 3, 1 / 3, 0]) and a[3, 3] == 1
