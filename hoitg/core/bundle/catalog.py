"""The object catalog: template meshes, 64 keypoints and their 64x64 adjacency.

Reads and writes the reference code's ``_info.json`` format,
``{name: {"path": mesh file, "kps": 64x3, "graph": 64x64}}``, names in file order =
object ids, so a user's BEHAVE/InterCap template folder can replace ours; an entry may add ``"symmetry"``
(``hoitg.core.bundle.symmetry.parse_declared``), else the template's symmetries are found from its surface,
and ``"front"`` ([x, y, z] in the object's frame: the way a person sitting on it or leaning back against it
faces, e.g. a chair's seat away from its back; ``hoitg.core.fit.object_search``'s facing prior). Torch-free.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

BEHAVE_OBJECTS = [
    "backpack", "basketball", "boxlarge", "boxlong", "boxmedium", "boxsmall", "boxtiny",
    "chairblack", "chairwood", "keyboard", "monitor", "plasticcontainer", "stool", "suitcase",
    "tablesmall", "tablesquare", "toolbox", "trashbin", "yogaball", "yogamat",
]
NUM_KEYPOINTS = 64
GRAPH_NEIGHBOURS = 10


class CatalogError(ValueError):
    """A catalog folder or one of its files is missing or malformed."""


class UnknownObjectError(KeyError):
    def __init__(self, query, names):
        self.query, self.names = query, list(names)
        super().__init__(f"unknown object {query!r}; valid names: {', '.join(self.names)} "
                         f"(or an id 0..{len(self.names) - 1})")

    def __str__(self):
        return self.args[0]


def farthest_point_sampling(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Indices of k points, each the farthest from those already chosen."""
    chosen = [start]
    dist = np.linalg.norm(points - points[start], axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.asarray(chosen)


def keypoint_adjacency(kps: np.ndarray, k: int = GRAPH_NEIGHBOURS) -> np.ndarray:
    """The supplement's object graph: each keypoint's k nearest neighbours (itself
    excluded) weighted by inverse distance, zero elsewhere, rows normalised to 1."""
    d = np.linalg.norm(kps[:, None] - kps[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    nn = np.argsort(d, axis=1)[:, :k]
    a = np.zeros_like(d)
    rows = np.arange(len(kps))[:, None]
    a[rows, nn] = 1.0 / np.maximum(d[rows, nn], 1e-9)
    return a / a.sum(1, keepdims=True)


@dataclass
class ObjectTemplate:
    name: str
    vertices: np.ndarray  # [V,3] metres, object frame
    faces: np.ndarray  # [F,3]
    keypoints: np.ndarray  # [64,3]
    graph: np.ndarray  # [64,64]
    mesh_file: str = ""
    symmetry: object = None  # hoitg.core.bundle.symmetry.Symmetry where the catalog declares it (else found on use)
    front: np.ndarray | None = None  # [3] unit, object frame: the way its sitter faces (a chair's); None: no such side

    @property
    def extents(self) -> list[float]:
        return (self.vertices.max(0) - self.vertices.min(0)).tolist()


@dataclass
class Catalog:
    objects: list[ObjectTemplate]
    root: Path | None = None
    _by_name: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        self._by_name = {o.name: i for i, o in enumerate(self.objects)}

    @property
    def names(self) -> list[str]:
        return [o.name for o in self.objects]

    def __len__(self):
        return len(self.objects)

    def index(self, query) -> int:
        """A name or an id (int or ASCII-digit string) -> id; UnknownObjectError otherwise.

        Names match exactly (after trimming spaces); ids are ASCII digits only: ``str.isdigit``
        also takes '\u00b2' and '\u0667', which ``int`` then reads as something else or refuses."""
        if isinstance(query, bool):
            raise UnknownObjectError(query, self.names)
        q = query.strip() if isinstance(query, str) else query
        if isinstance(q, str) and len(q) > 200:
            raise UnknownObjectError(q[:40] + "...", self.names)
        if isinstance(q, (int, np.integer)) or (isinstance(q, str) and q.isascii() and q.isdigit() and len(q) <= 9):
            i = int(q)
            if 0 <= i < len(self.objects):
                return i
            raise UnknownObjectError(query, self.names)
        name = str(query).strip()
        if name not in self._by_name:
            raise UnknownObjectError(query, self.names)
        return self._by_name[name]

    def __getitem__(self, query) -> ObjectTemplate:
        return self.objects[self.index(query)]

    def keypoints_array(self) -> np.ndarray:
        return np.stack([o.keypoints for o in self.objects]).astype(np.float32)

    def graphs_array(self) -> np.ndarray:
        return np.stack([o.graph for o in self.objects]).astype(np.float32)

    def network_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(keypoints [O, 64, 3], adjacency [O, 64, 64]) float32, stacked once: the network's
        per-object inputs, indexed by object id for every request (treat them as read-only)."""
        if getattr(self, "_network_arrays", None) is None:
            self._network_arrays = (self.keypoints_array(), self.graphs_array())
        return self._network_arrays

    def sha256(self) -> str:
        """SHA-256 of what the network and the evaluation read: names in order, keypoints,
        adjacency and template meshes (float32/int64), independent of file layout."""
        import hashlib

        h = hashlib.sha256()
        for o in self.objects:
            h.update(o.name.encode() + b"\0")
            for a in (o.keypoints.astype("<f4"), o.graph.astype("<f4"), o.vertices.astype("<f4"),
                      o.faces.astype("<i8")):
                h.update(str(a.shape).encode())
                h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()

    # --------------------------------------------------------------- _info.json
    @classmethod
    def load(cls, folder: str | Path) -> "Catalog":
        import trimesh

        folder = Path(folder)
        info_path = folder / "_info.json" if folder.is_dir() else folder
        folder = info_path.parent
        if not info_path.is_file():
            raise CatalogError(f"object catalog {info_path} not found: a catalog folder holds _info.json "
                               "and the template meshes it names")
        try:
            info = json.loads(info_path.read_text())
        except json.JSONDecodeError as e:
            raise CatalogError(f"{info_path} is not valid JSON ({e})") from e
        objects = []
        for name, entry in info.items():
            try:
                kps = np.asarray(entry["kps"], dtype=np.float64)
                mesh_file = entry["path"]
            except (KeyError, TypeError) as e:
                raise CatalogError(f"{info_path}: entry {name!r} lacks 'path' or 'kps'") from e
            if kps.ndim != 2 or kps.shape[1] != 3:
                raise CatalogError(f"{info_path}: {name!r} keypoints have shape {kps.shape}, expected [K,3]")
            graph = np.asarray(entry["graph"], dtype=np.float64) if "graph" in entry else keypoint_adjacency(kps)
            if graph.shape != (len(kps), len(kps)):
                raise CatalogError(f"{info_path}: {name!r} graph has shape {graph.shape}, expected {(len(kps),) * 2}")
            mesh_path = Path(mesh_file)
            if not mesh_path.is_absolute():
                mesh_path = folder / mesh_path
            if not mesh_path.is_file():
                # the reference's files hold absolute paths of the authors' machine: try the folder
                alt = folder / Path(mesh_file).name
                if not alt.is_file():
                    alt = folder / name / Path(mesh_file).name
                if not alt.is_file():
                    raise CatalogError(f"{info_path}: mesh {mesh_file!r} of {name!r} not found")
                mesh_path = alt
            mesh = trimesh.load(mesh_path, force="mesh", process=False)
            obj = ObjectTemplate(name, np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces), kps, graph,
                                 str(mesh_path.relative_to(folder)) if mesh_path.is_relative_to(folder) else str(mesh_path))
            if "symmetry" in entry:  # declared: used instead of the one found from the surface
                from hoitg.core.bundle.symmetry import declare, parse_declared

                try:
                    obj.symmetry = parse_declared(entry["symmetry"], obj.vertices, obj.faces)
                except ValueError as e:
                    raise CatalogError(f"{info_path}: {name!r}: {e}") from None
                declare(obj.vertices, obj.faces, obj.symmetry)
            if "front" in entry:
                try:
                    obj.front = parse_front(entry["front"])
                except ValueError as e:
                    raise CatalogError(f"{info_path}: {name!r}: {e}") from None
            objects.append(obj)
        return cls(objects, folder)

    def save(self, folder: str | Path) -> Path:
        import trimesh

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        info = {}
        for o in self.objects:
            mesh_file = f"{o.name}.obj"
            trimesh.Trimesh(o.vertices, o.faces, process=False).export(folder / mesh_file)
            info[o.name] = {"path": mesh_file, "kps": np.asarray(o.keypoints).tolist(),
                            "graph": np.asarray(o.graph).tolist()}
            if o.symmetry is not None:
                from hoitg.core.bundle.symmetry import to_declared

                info[o.name]["symmetry"] = to_declared(o.symmetry)
            if o.front is not None:
                info[o.name]["front"] = [float(v) for v in o.front]
        (folder / "_info.json").write_text(json.dumps(info))
        return folder


def parse_front(value) -> np.ndarray:
    """A catalog entry's ``"front"`` -> a unit [3] vector; ValueError saying what is wrong."""
    try:
        v = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        v = np.zeros(0)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) < 1e-6:
        raise ValueError(f"'front' must be a non-zero [x, y, z] direction in the object's frame, not {value!r}")
    return v / np.linalg.norm(v)


def default_catalog_dir() -> Path:
    from hoitg import DATA_DIR

    return DATA_DIR / "objects"


def load_catalog(folder: str | Path | None = None) -> Catalog:
    return Catalog.load(folder or default_catalog_dir())
