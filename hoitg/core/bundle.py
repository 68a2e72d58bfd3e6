"""The export bundle: the contract between training and serving. Torch-free.

A bundle folder holds ``model.onnx``, ``manifest.json``, ``body/faces.npy`` (the full
mesh's triangles), ``objects/`` (an ``_info.json`` catalog with its template meshes),
and optional extras listed in the manifest. Loading verifies the manifest and the
SHA-256 of every file it lists, and names the bad file when something is wrong.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hoitg.core.catalog import Catalog, CatalogError

FORMAT_VERSION = 1
INPUTS = {
    "image": {"shape": ["B", 5, 512, 512], "dtype": "float32"},
    "object_id": {"shape": ["B"], "dtype": "int64"},
    "object_keypoints": {"shape": ["B", 64, 3], "dtype": "float32"},
    "object_adjacency": {"shape": ["B", 64, 64], "dtype": "float32"},
}
REQUIRED_OUTPUTS = ["human_vertices", "human_joints", "object_keypoints_refined", "object_rotation",
                    "object_translation", "camera_translation"]


class BundleError(ValueError):
    """A bundle is missing a file, or a file does not match its manifest."""


@dataclass(frozen=True)
class Preprocessing:
    crop_px: int = 512
    box_expansion: float = 1.3
    mask_threshold: int = 128

    @classmethod
    def from_manifest(cls, manifest: dict) -> "Preprocessing":
        p = manifest.get("preprocessing", {}) or {}
        return cls(int(p.get("crop_px", cls.crop_px)), float(p.get("box_expansion", cls.box_expansion)),
                   int(p.get("mask_threshold", cls.mask_threshold)))


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_manifest(folder: Path, manifest: dict) -> Path:
    """Fill ``files`` with the SHA-256 and size of every file in the folder, then write it."""
    folder = Path(folder)
    files = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != "manifest.json":
            files[p.relative_to(folder).as_posix()] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
    manifest = dict(manifest, format_version=FORMAT_VERSION, files=files)
    path = folder / "manifest.json"
    path.write_text(json.dumps(manifest, indent=2))
    return path


@dataclass
class Bundle:
    root: Path
    manifest: dict
    catalog: Catalog
    faces: np.ndarray

    @property
    def preprocessing(self) -> "Preprocessing":
        """The crop the network was trained on, as the manifest records it (every consumer reads it
        from here: a bundle made with other values is served with its own)."""
        return Preprocessing.from_manifest(self.manifest)

    @property
    def onnx_path(self) -> Path:
        return self.root / self.manifest.get("model_file", "model.onnx")

    @property
    def name(self) -> str:
        return self.manifest.get("name", self.root.name)

    @property
    def trained(self) -> bool:
        return bool(self.manifest.get("provenance", {}).get("trained", False))

    @property
    def num_vertices(self) -> int:
        return int(self.manifest["body"]["vertex_count"])

    def path(self, key: str) -> Path | None:
        rel = self.manifest.get("extras", {}).get(key)
        return self.root / rel if rel else None

    @classmethod
    def load(cls, folder: str | Path, verify: bool = True) -> "Bundle":
        root = Path(folder)
        mpath = root / "manifest.json"
        if not root.is_dir():
            raise BundleError(f"bundle folder {root} not found; export one with 'hoitg export'")
        if not mpath.is_file():
            raise BundleError(f"{mpath} is missing: {root} is not an export bundle (make one with 'hoitg export')")
        try:
            manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise BundleError(f"{mpath} is not valid JSON ({e}); re-export the bundle") from e
        version = manifest.get("format_version")
        if version != FORMAT_VERSION:
            raise BundleError(f"{mpath}: format_version {version!r}, this hoitg reads {FORMAT_VERSION}; "
                              "re-export the bundle with this version")
        for key in ("files", "body", "outputs", "preprocessing", "camera"):
            if key not in manifest:
                raise BundleError(f"{mpath}: the manifest lacks {key!r}; re-export the bundle")
        missing = [o for o in REQUIRED_OUTPUTS if o not in manifest["outputs"]]
        if missing:
            raise BundleError(f"{mpath}: outputs {missing} are missing from the manifest")
        if verify:
            for rel, meta in manifest["files"].items():
                p = root / rel
                if not p.is_file():
                    raise BundleError(f"bundle file {rel} is missing from {root} (listed in manifest.json)")
                if p.stat().st_size != meta["bytes"] or sha256_file(p) != meta["sha256"]:
                    raise BundleError(f"bundle file {rel} does not match its SHA-256 in manifest.json: "
                                      "the file was changed or truncated; re-export or re-download the bundle")
        model_file = manifest.get("model_file", "model.onnx")
        if model_file not in manifest["files"]:
            raise BundleError(f"{mpath}: {model_file} is not listed in files")
        try:
            catalog = Catalog.load(root / "objects")
        except CatalogError as e:
            raise BundleError(f"bundle catalog: {e}") from e
        faces = np.load(root / "body" / "faces.npy")
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.max() >= manifest["body"]["vertex_count"]:
            raise BundleError(f"{root / 'body' / 'faces.npy'}: not triangles of a {manifest['body']['vertex_count']}-vertex mesh")
        return cls(root, manifest, catalog, faces)


def describe_bundle(bundle: Bundle) -> dict:
    """What a bundle can reproduce: what it was made from and how its inputs are prepared."""
    m = bundle.manifest
    body = m["body"]
    prov = m.get("provenance", {})
    return {
        "bundle": str(bundle.root), "name": bundle.name, "config": m.get("config"),
        "configuration": m.get("configuration", "not recorded (exported before configurations were recorded)"),
        "body": {"model": body["model"], "vertex_count": body["vertex_count"],
                 "arrays_sha256": body.get("arrays_sha256", "not recorded")},
        "catalog": {"objects": len(bundle.catalog), "sha256": m.get("catalog", {}).get("sha256") or bundle.catalog.sha256(),
                    "source": m.get("catalog", {}).get("source", "not recorded")},
        "preprocessing": m["preprocessing"], "precision": m.get("precision"),
        "segmenter": "segmenter.onnx" in m["files"],
        "trained": bool(prov.get("trained", False)),
        "provenance": {k: v for k, v in prov.items() if k != "metrics"},
        "metrics": prov.get("metrics"),
        "export": m.get("export", {}),
    }
