"""Mesh hierarchy full -> 1723 -> 431 vertices for any body topology.

Coarse levels come from quadric decimation (``fast_simplification``), bisected on
the reduction ratio until the vertex count is exact. Down-sampling maps each coarse
vertex to the barycentric point of its closest point on the finer surface;
up-sampling maps each fine vertex to its closest point on the coarser surface.
Both are stored as fixed-width sparse rows (indices [N,K], weights [N,K]) so that
the network applies them with a gather (ONNX-friendly, no dense 13718x1723 matrix).
A user's METRO/Graphormer ``mesh_downsampling.npz`` (SMPL-H) is read the same way.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

LEVELS = (1723, 431)


@dataclass
class SparseRows:
    """A row-sparse matrix [N, M]: row i = sum_k weights[i,k] * e_{indices[i,k]}."""

    indices: np.ndarray  # [N, K] int64
    weights: np.ndarray  # [N, K] float32
    n_cols: int

    @classmethod
    def from_dense(cls, m) -> "SparseRows":
        import scipy.sparse as sp

        m = sp.csr_matrix(m)
        k = max(1, int(np.diff(m.indptr).max()))
        idx = np.zeros((m.shape[0], k), dtype=np.int64)
        w = np.zeros((m.shape[0], k), dtype=np.float32)
        for i in range(m.shape[0]):
            s, e = m.indptr[i], m.indptr[i + 1]
            idx[i, : e - s] = m.indices[s:e]
            w[i, : e - s] = m.data[s:e]
        return cls(idx, w, m.shape[1])

    def to_dense(self) -> np.ndarray:
        out = np.zeros((self.indices.shape[0], self.n_cols))
        np.add.at(out, (np.repeat(np.arange(len(self.indices)), self.indices.shape[1]), self.indices.ravel()),
                  self.weights.ravel())
        return out

    def apply(self, x: np.ndarray) -> np.ndarray:
        """x [..., M, C] -> [..., N, C]."""
        return (x[..., self.indices, :] * self.weights[..., None]).sum(-2)


def decimate_exact(vertices: np.ndarray, faces: np.ndarray, n_target: int):
    """Quadric decimation to exactly ``n_target`` vertices (bisection on the ratio)."""
    import fast_simplification

    lo, hi = 0.0, 1.0
    best = None
    for _ in range(60):
        mid = (lo + hi) / 2
        v, f = fast_simplification.simplify(vertices.astype(np.float32), faces.astype(np.int32), target_reduction=mid)
        if best is None or abs(len(v) - n_target) < abs(len(best[0]) - n_target):
            best = (v, f)
        if len(v) == n_target:
            return v.astype(np.float64), f.astype(np.int64)
        lo, hi = (mid, hi) if len(v) > n_target else (lo, mid)
    raise RuntimeError(f"decimation could not reach exactly {n_target} vertices (closest {len(best[0])})")


def barycentric_rows(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> SparseRows:
    """Each point -> barycentric weights of its closest point on the mesh (3 nonzeros)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    closest, _, tri = trimesh.proximity.closest_point(mesh, points)
    corners = vertices[faces[tri]]
    bary = trimesh.triangles.points_to_barycentric(corners, closest)
    bary = np.clip(bary, 0, None)
    bary /= bary.sum(1, keepdims=True)
    return SparseRows(faces[tri].astype(np.int64), bary.astype(np.float32), len(vertices))


def normalized_adjacency(faces: np.ndarray, n: int) -> np.ndarray:
    """Row-normalised mesh adjacency with self-loops, dense [n, n]."""
    a = np.eye(n)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        a[faces[:, i], faces[:, j]] = 1
        a[faces[:, j], faces[:, i]] = 1
    return (a / a.sum(1, keepdims=True)).astype(np.float32)


@dataclass
class MeshHierarchy:
    """down[i]: level i -> i+1, up[i]: level i+1 -> i, level 0 = the full mesh."""

    down: list  # [SparseRows full->1723, 1723->431]
    up: list  # [SparseRows 1723->full, 431->1723]
    adjacency_431: np.ndarray  # [431, 431]
    faces: list  # faces per level (None where unknown)

    @property
    def sizes(self) -> list[int]:
        return [self.down[0].n_cols, self.down[0].indices.shape[0], self.down[1].indices.shape[0]]

    def save(self, path: str | Path) -> None:
        arrays = {"adjacency_431": self.adjacency_431}
        for i, (d, u) in enumerate(zip(self.down, self.up)):
            arrays.update({f"down{i}_idx": d.indices, f"down{i}_w": d.weights, f"down{i}_cols": d.n_cols,
                           f"up{i}_idx": u.indices, f"up{i}_w": u.weights, f"up{i}_cols": u.n_cols})
        for i, f in enumerate(self.faces):
            if f is not None:
                arrays[f"faces{i}"] = f
        np.savez_compressed(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> "MeshHierarchy":
        d = np.load(path)
        rows = lambda k: SparseRows(d[f"{k}_idx"], d[f"{k}_w"], int(d[f"{k}_cols"]))  # noqa: E731
        return cls([rows("down0"), rows("down1")], [rows("up0"), rows("up1")], d["adjacency_431"],
                   [d[f"faces{i}"] if f"faces{i}" in d.files else None for i in range(3)])

    def round_trip(self, vertices: np.ndarray) -> np.ndarray:
        """full -> 431 -> full, for measuring the hierarchy's error."""
        coarse = self.down[1].apply(self.down[0].apply(vertices))
        return self.up[0].apply(self.up[1].apply(coarse))


def build_hierarchy(vertices: np.ndarray, faces: np.ndarray, levels=LEVELS) -> MeshHierarchy:
    """Decimate full -> levels[0] -> levels[1] and build the sampling matrices."""
    vs, fs = [np.asarray(vertices, np.float64)], [np.asarray(faces, np.int64)]
    for n in levels:
        v, f = decimate_exact(vs[-1], fs[-1], n)
        vs.append(v)
        fs.append(f)
    down = [barycentric_rows(vs[i + 1], vs[i], fs[i]) for i in range(len(levels))]
    up = [barycentric_rows(vs[i], vs[i + 1], fs[i + 1]) for i in range(len(levels))]
    return MeshHierarchy(down, up, normalized_adjacency(fs[-1], levels[-1]), fs)


def read_metro(path: str | Path, need=("A", "U", "D"), error: type[Exception] = ValueError) -> dict:
    """The one reader of a METRO/Graphormer ``mesh_downsampling.npz`` (object arrays of scipy sparse
    or dense matrices, pickled with Python 2): ``{key: [csr_matrix, ...]}`` for the keys in ``need``;
    anything else raises ``error`` naming the file."""
    import scipy.sparse as sp

    path = Path(path)
    try:
        d = np.load(path, allow_pickle=True, encoding="latin1")
        return {k: [sp.csr_matrix(m if sp.issparse(m) else np.asarray(m)) for m in d[k]] for k in need}
    except Exception as e:
        raise error(f"{path}: not a METRO mesh_downsampling file with {', '.join(need)} ({e})") from e


def from_metro_npz(path: str | Path, adjacency_431: np.ndarray | None = None) -> MeshHierarchy:
    """A METRO/Graphormer ``mesh_downsampling.npz`` (A, U, D).

    D[0]: 6890->1723, D[1]: 1723->431; U[0]: 1723->6890, U[1]: 431->1723. The 431
    adjacency is A[2] with self-loops, row-normalised, unless given.
    """
    m = read_metro(path)
    down = [SparseRows.from_dense(m["D"][i]) for i in range(2)]
    up = [SparseRows.from_dense(m["U"][i]) for i in range(2)]
    if adjacency_431 is None:
        a = m["A"][2].toarray()
        a = ((a + np.eye(a.shape[0])) > 0).astype(np.float64)
        adjacency_431 = (a / a.sum(1, keepdims=True)).astype(np.float32)
    sizes = [down[0].n_cols, down[0].indices.shape[0], down[1].indices.shape[0]]
    if sizes != [6890, 1723, 431]:
        raise ValueError(f"{path}: expected 6890 -> 1723 -> 431 vertices, found {sizes}")
    return MeshHierarchy(down, up, adjacency_431, [None, None, None])


def anny_hierarchy_path() -> Path:
    from hoitg import DATA_DIR

    return DATA_DIR / "body" / "anny_hierarchy.npz"


def hierarchy_for(body) -> MeshHierarchy:
    """The hierarchy of a body model: Anny's is shipped; others are built from the faces."""
    if body.name == "anny" and anny_hierarchy_path().is_file():
        return MeshHierarchy.load(anny_hierarchy_path())
    return build_hierarchy(body.v_template.cpu().numpy(), body.faces.cpu().numpy())
