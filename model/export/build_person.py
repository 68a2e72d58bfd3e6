"""Build step: MediaPipe's BlazePose TFLite files -> ONNX, added to a bundle as its person model.

``python -m hoitg.model.export.build_person --export exports/default [--tflite-dir DIR | --mediapipe-python PY]``

The ``mediapipe==0.10.14`` wheel ships the two models inside the package (later releases ship
none): ``mediapipe/modules/pose_detection/pose_detection.tflite`` and
``mediapipe/modules/pose_landmark/pose_landmark_full.tflite`` (Apache-2.0). mediapipe itself
drags jax and a second OpenCV, so it lives in its own virtual environment (``scripts/test.sh``
makes ``.venv-mediapipe``); this step only reads its files. It converts both with our own
converter (``hoitg.model.export.tflite_onnx``), checks each ONNX file against the TFLite interpreter
where ``ai-edge-litert`` is importable (it reports the largest difference), and writes
``person/pose_detection.onnx``, ``person/pose_landmark_full.onnx``, mediapipe's LICENSE and a
NOTICE with the origin into the bundle, with a ``person_model`` manifest entry (the TFLite
files' SHA-256, the converter, the mediapipe version). The service runs them with onnxruntime.
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

log = logging.getLogger("hoitg.build_person")
MEDIAPIPE_VERSION = "0.10.14"
FILES = {"detector": ("pose_detection", "pose_detection.tflite"),
         "landmarks": ("pose_landmark", "pose_landmark_full.tflite")}
NOTICE = """BlazePose person model (pose detection + full pose landmark models)

Origin: the mediapipe {version} wheel (PyPI), files mediapipe/modules/pose_detection/pose_detection.tflite
and mediapipe/modules/pose_landmark/pose_landmark_full.tflite, by Google LLC (the MediaPipe authors).
Licence: Apache License 2.0 (LICENSE beside this file, copied from that wheel).
Model card: "BlazePose GHUM 3D" (MediaPipe Pose), https://developers.google.com/mediapipe (the model card
linked from MediaPipe's pose solution documentation).
Modification: converted from TFLite to ONNX by hoitg.model.export.tflite_onnx (same weights; fp16 weights kept
as fp16 initialisers with a Cast; sparse weights densified). SHA-256 of the source files:
{sha}
"""


def find_mediapipe(python: str | None) -> Path:
    """The installed mediapipe package folder, via ``python`` (a venv's interpreter) or this one."""
    if python is None:
        try:
            import mediapipe  # noqa: F401

            return Path(mediapipe.__file__).parent
        except ImportError:
            raise SystemExit("mediapipe is not importable here: pass --mediapipe-python .venv-mediapipe/bin/python "
                             f"(a venv with mediapipe=={MEDIAPIPE_VERSION}) or --tflite-dir") from None
    out = subprocess.run([python, "-c", "import mediapipe, os; print(os.path.dirname(mediapipe.__file__)); "
                          "print(mediapipe.__version__)"], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"{python} cannot import mediapipe: {out.stderr.strip()[-300:]}")
    folder, version = out.stdout.split()
    if version != MEDIAPIPE_VERSION:
        log.warning("mediapipe %s found; the models were checked with %s", version, MEDIAPIPE_VERSION)
    return Path(folder)


def litert_check(tflite: Path, onnx_path: Path, python: str | None) -> float | None:
    """Largest |ONNX - TFLite| over the outputs on a random input (None without ai-edge-litert)."""
    import numpy as np
    from hoitg.core.runtime.onnx_session import open_session

    sess = open_session(onnx_path)
    shape = sess.get_inputs()[0].shape
    x = np.random.default_rng(0).random(shape, dtype=np.float32)
    ours = sess.run(None, {"input": x})
    code = ("import sys, numpy as np; from ai_edge_litert.interpreter import Interpreter; "
            "it = Interpreter(model_path=sys.argv[1]); it.allocate_tensors(); x = np.load(sys.argv[2]); "
            "it.set_tensor(it.get_input_details()[0]['index'], x); it.invoke(); "
            "outs = sorted(it.get_output_details(), key=lambda d: d['name']); "
            "np.savez(sys.argv[3], *[it.get_tensor(d['index']) for d in outs])")
    tmp = onnx_path.parent / ".check"
    tmp.mkdir(exist_ok=True)
    try:
        np.save(tmp / "x.npy", x)
        r = subprocess.run([python or sys.executable, "-c", code, str(tflite), str(tmp / "x.npy"), str(tmp / "ref.npz")],
                           capture_output=True, text=True)
        if r.returncode != 0:
            log.warning("no TFLite check (ai-edge-litert not importable): %s", r.stderr.strip().splitlines()[-1:])
            return None
        ref = np.load(tmp / "ref.npz")
        return float(max(np.abs(o - ref[f"arr_{i}"]).max() / max(1.0, np.abs(ref[f"arr_{i}"]).max())
                         for i, o in enumerate(ours)))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def build(export: Path, tflite_dir: Path | None = None, python: str | None = None) -> dict:
    from hoitg.core.bundle.bundle import Bundle, sha256_file, write_manifest
    from hoitg.model.export.tflite_onnx import convert

    export = Path(export)
    bundle = Bundle.load(export)
    mp_dir = None if tflite_dir else find_mediapipe(python)
    out = export / "person"
    out.mkdir(exist_ok=True)
    entry = {"kind": "mediapipe-blazepose", "mediapipe_version": MEDIAPIPE_VERSION, "licence": "Apache-2.0",
             "converter": "hoitg.model.export.tflite_onnx", "files": {}, "tflite_sha256": {}, "max_rel_dev_vs_tflite": {}}
    for key, (module, name) in FILES.items():
        src = Path(tflite_dir) / name if tflite_dir else mp_dir / "modules" / module / name
        if not src.is_file():
            raise SystemExit(f"{src} not found: is mediapipe {MEDIAPIPE_VERSION} installed (later releases ship no models)?")
        dst = out / name.replace(".tflite", ".onnx")
        spec = convert(src, dst)
        entry["files"][key] = f"person/{dst.name}"
        entry["tflite_sha256"][name] = sha256_file(src)
        entry[f"{key}_outputs"] = spec["outputs"]
        entry["max_rel_dev_vs_tflite"][key] = litert_check(src, dst, python)
        log.info("%s -> %s (%s)", src.name, dst, spec["ops"])
    licence = (mp_dir.parent / f"mediapipe-{MEDIAPIPE_VERSION}.dist-info" / "LICENSE") if mp_dir else None
    if licence is not None and licence.is_file():
        shutil.copy(licence, out / "LICENSE")
    elif not (out / "LICENSE").is_file():
        raise SystemExit("mediapipe's LICENSE not found beside the package: copy it to person/LICENSE")
    sha = "\n".join(f"  {k}: {v}" for k, v in entry["tflite_sha256"].items())
    (out / "NOTICE").write_text(NOTICE.format(version=MEDIAPIPE_VERSION, sha=sha))
    entry["notice"] = "person/NOTICE"
    manifest = dict(bundle.manifest)
    manifest.pop("files", None)
    manifest["person_model"] = entry
    write_manifest(export, manifest)
    Bundle.load(export)
    return entry


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hoitg.model.export.build_person", description=__doc__.split("\n\n")[0])
    ap.add_argument("--export", required=True, help="the bundle folder to add person/ to")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--tflite-dir", help="a folder holding pose_detection.tflite and pose_landmark_full.tflite")
    g.add_argument("--mediapipe-python", help=f"the python of a venv with mediapipe=={MEDIAPIPE_VERSION}")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    entry = build(Path(args.export), Path(args.tflite_dir) if args.tflite_dir else None, args.mediapipe_python)
    print(json.dumps({k: entry[k] for k in ("files", "max_rel_dev_vs_tflite", "tflite_sha256")}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
