"""The export bundle: the contract between training and serving. Torch-free.

A bundle folder holds ``model.onnx``, ``manifest.json``, ``body/faces.npy`` (the full
mesh's triangles), ``objects/`` (an ``_info.json`` catalog with its template meshes),
and optional extras listed in the manifest. Loading verifies the manifest and the
SHA-256 of every file it lists, and names the bad file when something is wrong.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields
from functools import cached_property
from pathlib import Path

import numpy as np

from hoitg.core.bundle.catalog import Catalog, CatalogError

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
    """How a photo becomes the network's input. The defaults are the paper's (and the only place
    they are written down); a bundle records its own values and every consumer reads them."""
    crop_px: int = 512  # the 5-channel crop's side
    body_input_px: int = 256  # the body branch's input (the crop resized)
    box_expansion: float = 1.3  # the interaction box, squared, grows by this
    mask_threshold: int = 128  # mask pixels with a colour channel >= this are foreground

    @classmethod
    def from_manifest(cls, manifest: dict) -> "Preprocessing":
        p = manifest.get("preprocessing", {}) or {}
        return cls(int(p.get("crop_px", cls.crop_px)), int(p.get("body_input_px", cls.body_input_px)),
                   float(p.get("box_expansion", cls.box_expansion)), int(p.get("mask_threshold", cls.mask_threshold)))

    def to_manifest(self) -> dict:
        e = f"{self.box_expansion:g}"
        return {"crop_px": self.crop_px, "body_input_px": self.body_input_px, "box_expansion": self.box_expansion,
                "box_aspect": 1.0, "normalisation": "RGB / 255, no mean or std", "mask_threshold": self.mask_threshold,
                "channels": ["R", "G", "B", "human_mask", "object_mask"],
                "box_default": f"union of the two masks' boxes (or the whole image without masks), squared, expanded {e}x"}


PAPER_PREPROCESSING = Preprocessing()  # the paper's values (the defaults); a bundle's own come from Bundle.preprocessing


@dataclass(frozen=True)
class BodySpec:
    model: str  # anny | smplh
    vertex_count: int
    joint_count: int = 73
    arrays_sha256: str | None = None  # of the body arrays the weights were trained with
    faces_file: str = "body/faces.npy"
    frame: str = "pelvis-relative, metres, camera axes (x right, y down, z forward)"


@dataclass(frozen=True)
class RuntimeHints:
    """What a runtime other than onnxruntime fp32 may deviate by and still be chosen."""
    tolerance_mm: float = 1.0  # mean human-vertex deviation from onnxruntime fp32 on the probe inputs


@dataclass(frozen=True)
class BundleSpec:
    """The bundle's contract, as ``hoitg export`` writes it and every consumer reads it: the
    network's inputs and outputs, how inputs are prepared, the body and catalog the weights belong
    to, the numeric precision and the runtime hints. ``manifest.json`` holds it (with provenance
    and every file's SHA-256 beside it)."""
    name: str
    config: str
    body: BodySpec
    outputs: dict
    preprocessing: Preprocessing = field(default_factory=Preprocessing)
    inputs: dict = field(default_factory=lambda: dict(INPUTS))
    camera: dict = field(default_factory=dict)
    precision: str = "fp32"
    catalog: dict = field(default_factory=dict)
    runtime: RuntimeHints = field(default_factory=RuntimeHints)
    model_file: str = "model.onnx"
    extras: dict = field(default_factory=dict)

    @classmethod
    def from_manifest(cls, manifest: dict, where: str = "manifest.json") -> "BundleSpec":
        for key in ("body", "outputs", "preprocessing", "camera"):
            if key not in manifest:
                raise BundleError(f"{where}: the manifest lacks {key!r}; re-export the bundle")
        missing = [o for o in REQUIRED_OUTPUTS if o not in manifest["outputs"]]
        if missing:
            raise BundleError(f"{where}: outputs {missing} are missing from the manifest")
        b = manifest["body"]
        known = {f.name for f in fields(BodySpec)}
        try:
            body = BodySpec(**{k: v for k, v in b.items() if k in known})
        except TypeError as e:
            raise BundleError(f"{where}: the manifest's body is incomplete ({e}); re-export the bundle") from e
        hints = manifest.get("runtime", {}) or {}
        tol = hints.get("tolerance_mm", manifest.get("runtime_tolerance_mm", RuntimeHints.tolerance_mm))
        return cls(name=manifest.get("name", ""), config=manifest.get("config", ""), body=body,
                   outputs=manifest["outputs"], preprocessing=Preprocessing.from_manifest(manifest),
                   inputs=manifest.get("inputs", dict(INPUTS)), camera=manifest["camera"],
                   precision=manifest.get("precision", "fp32"), catalog=manifest.get("catalog", {}),
                   runtime=RuntimeHints(float(tol)), model_file=manifest.get("model_file", "model.onnx"),
                   extras=manifest.get("extras", {}))

    def to_manifest(self) -> dict:
        """The manifest's fields for this spec (export adds provenance, configuration, export report
        and, on writing, ``files``)."""
        return {"name": self.name, "model_file": self.model_file, "config": self.config,
                "body": {k: v for k, v in asdict(self.body).items() if v is not None},
                "inputs": self.inputs, "outputs": self.outputs, "preprocessing": self.preprocessing.to_manifest(),
                "camera": self.camera, "precision": self.precision, "catalog": self.catalog,
                "runtime": asdict(self.runtime), "extras": self.extras}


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
    spec: BundleSpec

    @property
    def preprocessing(self) -> Preprocessing:
        """The crop the network was trained on, as the manifest records it (every consumer reads it
        from here: a bundle made with other values is served with its own)."""
        return self.spec.preprocessing

    @property
    def onnx_path(self) -> Path:
        return self.root / self.spec.model_file

    @property
    def name(self) -> str:
        return self.spec.name or self.root.name

    @property
    def trained(self) -> bool:
        return bool(self.manifest.get("provenance", {}).get("trained", False))

    @property
    def num_vertices(self) -> int:
        return int(self.spec.body.vertex_count)

    @cached_property
    def pose_body(self):
        """(BodyLBS or None, why not): the body's skinning data for the pose stage, read once per Bundle
        object (``hoitg.core.common.body.body_for_bundle``)."""
        from hoitg.core.common.body import body_for_bundle

        return body_for_bundle(self)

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
        if "files" not in manifest:
            raise BundleError(f"{mpath}: the manifest lacks 'files'; re-export the bundle")
        spec = BundleSpec.from_manifest(manifest, str(mpath))
        if verify:
            for rel, meta in manifest["files"].items():
                p = root / rel
                if not p.is_file():
                    raise BundleError(f"bundle file {rel} is missing from {root} (listed in manifest.json)")
                if p.stat().st_size != meta["bytes"] or sha256_file(p) != meta["sha256"]:
                    raise BundleError(f"bundle file {rel} does not match its SHA-256 in manifest.json: "
                                      "the file was changed or truncated; re-export or re-download the bundle")
        if spec.model_file not in manifest["files"]:
            raise BundleError(f"{mpath}: {spec.model_file} is not listed in files")
        try:
            catalog = Catalog.load(root / "objects")
        except CatalogError as e:
            raise BundleError(f"bundle catalog: {e}") from e
        faces = np.load(root / spec.body.faces_file)
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.max() >= spec.body.vertex_count:
            raise BundleError(f"{root / spec.body.faces_file}: not triangles of a {spec.body.vertex_count}-vertex mesh")
        return cls(root, manifest, catalog, faces, spec)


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
