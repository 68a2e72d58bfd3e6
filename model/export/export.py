"""Export a network to an ONNX bundle (``hoitg export``) and check runtime parity.

The bundle layout and its checks are in ``hoitg.core.bundle.bundle`` (torch-free); this
module writes it: ``model.onnx`` (dynamic batch), the body faces, the object
catalog, and ``manifest.json`` with preprocessing, camera convention, precision,
provenance and the SHA-256 of every file.
"""
from __future__ import annotations

from dataclasses import asdict

import json
import logging
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hoitg.core.bundle.bundle import INPUTS, BodySpec, BundleSpec, Preprocessing, write_manifest
from hoitg.core.bundle.catalog import load_catalog
from hoitg.core.runtime.onnx_session import open_session

log = logging.getLogger("hoitg.export")
OUTPUTS = ["human_vertices", "human_joints", "object_keypoints_refined", "object_rotation", "object_translation",
           "camera_translation", "hand_boxes_px256", "betas", "pose6d"]
OPSET = 17


class ExportWrapper(nn.Module):
    """The network with positional inputs and the bundle's named outputs, in order."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image, object_id, object_keypoints, object_adjacency):
        out = self.net(image, object_id, object_keypoints, object_adjacency)
        return tuple(out[k] for k in OUTPUTS)


def export_onnx(net, path: Path, batch: int = 2) -> Path:
    from hoitg.model.network.hoi_tg import example_inputs

    net = net.eval()
    wrapper = ExportWrapper(net)
    inputs = example_inputs(net, batch)
    axes = {name: {0: "B"} for name in list(INPUTS) + OUTPUTS}
    with torch.no_grad():
        torch.onnx.export(wrapper, inputs, str(path), input_names=list(INPUTS), output_names=OUTPUTS,
                          dynamic_axes=axes, opset_version=OPSET, dynamo=False, do_constant_folding=True)
    return path


def quantize(src: Path, dst: Path, precision: str) -> Path:
    if precision == "fp32":
        if src != dst:
            shutil.copy(src, dst)
        return dst
    if precision == "int8":
        from onnxruntime.quantization import QuantType, quantize_dynamic

        # only MatMuls with constant weights: quantizing activation-activation products (attention,
        # skinning, the Procrustes power iteration) would wreck them
        # and none inside the body model (skinning weights, shape basis: fixed geometry, not weights)
        import onnx

        body_nodes = [n.name for n in onnx.load(str(src), load_external_data=False).graph.node if "/body/" in n.name]
        quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"],
                         extra_options={"MatMulConstBOnly": True}, nodes_to_exclude=body_nodes)
        return dst
    if precision == "fp16w":
        return fp16_weights(src, dst)
    if precision == "fp16":
        import onnx
        from onnxruntime.transformers.float16 import convert_float_to_float16

        model = convert_float_to_float16(onnx.load(str(src)), keep_io_types=True)
        onnx.save(model, str(dst))
        return dst
    raise ValueError(f"unknown precision {precision!r}: fp32, fp16 or int8")


def fp16_weights(src: Path, dst: Path, min_size: int = 1024) -> Path:
    """Store the large float initializers as fp16, cast back to fp32 in the graph: half the file,
    fp32 arithmetic (onnxruntime folds the casts at load), only the weights' rounding as error."""
    import onnx
    from onnx import helper, numpy_helper

    model = onnx.load(str(src))
    g = model.graph
    keep, casts = [], []
    for init in g.initializer:
        if init.data_type == onnx.TensorProto.FLOAT and np.prod(init.dims) >= min_size:
            half = numpy_helper.from_array(numpy_helper.to_array(init).astype(np.float16), init.name + "__fp16")
            keep.append(half)
            casts.append(helper.make_node("Cast", [half.name], [init.name], to=onnx.TensorProto.FLOAT,
                                          name=init.name + "__to_fp32"))
        else:
            keep.append(init)
    del g.initializer[:]
    g.initializer.extend(keep)
    nodes = list(g.node)
    del g.node[:]
    g.node.extend(casts + nodes)
    onnx.save(model, str(dst))
    return dst


def parity(net, onnx_path: Path, batch: int = 2, seed: int = 123, threads: int = 0) -> dict:
    """ORT vs torch fp32 on fresh random inputs: vertex deviation in mm, and the largest absolute
    difference of every output (metres for positions, matrix entries for R, px256 for hand boxes)."""
    from hoitg.model.network.hoi_tg import example_inputs

    inputs = example_inputs(net, batch, seed=seed)
    with torch.no_grad():
        out = net.eval()(*inputs)
    sess = open_session(onnx_path, threads)
    feed = {k: v.numpy() for k, v in zip(INPUTS, inputs)}
    got = dict(zip(OUTPUTS, sess.run(OUTPUTS, feed)))
    ref = out["human_vertices"].numpy()
    dev = np.linalg.norm(got["human_vertices"].astype(np.float64) - ref, axis=-1) * 1000
    per_output = {k: float(np.abs(got[k].astype(np.float64) - out[k].numpy()).max()) for k in OUTPUTS}
    return {"batch": batch, "mean_vertex_dev_mm": float(dev.mean()), "max_vertex_dev_mm": float(dev.max()),
            "max_abs_dev": per_output}


def check_body_matches(body, recorded_sha256: str | None, what: str) -> None:
    """Refuse weights (a checkpoint, a bundle) made with other body arrays than ``body``'s."""
    from hoitg.model.body.lbs import body_arrays_sha256

    if recorded_sha256 and recorded_sha256 != body_arrays_sha256(body):
        raise ValueError(
            f"{what} was made with other body-model arrays than the {body.name!r} model loaded here "
            f"(SHA-256 {recorded_sha256[:12]}... vs {body_arrays_sha256(body)[:12]}...): pass the same "
            "--body and, for SMPL-H, the same --smplh-dir as in training")


def load_checkpoint_into(net, checkpoint: Path) -> dict:
    """Load a training checkpoint (``{"model": state_dict, ...}`` or a bare state dict); strict."""
    from hoitg.model.checkpoint import read_torch_file

    ckpt = read_torch_file(checkpoint)
    state = ckpt.get("model", ckpt) if isinstance(ckpt, dict) else ckpt
    trained = ckpt.get("state") if isinstance(ckpt, dict) else None
    if isinstance(trained, dict) and "config" in trained:
        residual = bool(trained.get("refine_residual", False))
        if residual != net.cfg.refine_residual:
            raise ValueError(
                f"checkpoint {checkpoint} was trained with refine_residual={residual}, but configuration "
                f"{net.cfg.name!r} has refine_residual={net.cfg.refine_residual}: its encoder's outputs would mean "
                f"something else. Fine-tune it into this configuration with 'hoitg train --init {checkpoint}'")
        check_body_matches(net.body, trained.get("body_sha256"), f"checkpoint {checkpoint}")
    missing, unexpected = net.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("body.")]
    if missing or unexpected:
        raise ValueError(f"checkpoint {checkpoint} does not fit the network: missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]} ({len(missing)} / {len(unexpected)} keys)")
    return ckpt if isinstance(ckpt, dict) else {}


def write_bundle(net, out: Path, precision: str = "fp32", catalog_dir=None, provenance: dict | None = None,
                 check_parity: bool = True, name: str | None = None, extras: dict | None = None) -> dict:
    from hoitg.model.body.lbs import body_arrays_sha256
    from hoitg.model.network.hoi_tg import CAMERA_DEPTH_SCALE, FOCAL_PX256, INPUT_PX, count_gmacs

    out = Path(out)
    tmp = Path(tempfile.mkdtemp(prefix=".export-", dir=out.parent if out.parent.exists() else None))
    t0 = time.time()
    try:
        fp32_path = tmp / "model_fp32.onnx"
        export_onnx(net, fp32_path)
        report = {"export_seconds": round(time.time() - t0, 1)}
        if check_parity:
            report["parity_fp32"] = parity(net, fp32_path)
        model_path = tmp / "model.onnx"
        quantize(fp32_path, model_path, precision)
        if precision != "fp32" and check_parity:
            report[f"parity_{precision}"] = parity(net, model_path)
        fp32_path.unlink()
        (tmp / "body").mkdir()
        np.save(tmp / "body" / "faces.npy", net.body.faces.numpy().astype(np.int32))
        catalog = load_catalog(catalog_dir)
        catalog.save(tmp / "objects")
        for rel, data in (extras or {}).items():
            p = tmp / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(p, **data) if rel.endswith(".npz") else p.write_text(json.dumps(data))
        cfg = net.cfg
        spec = BundleSpec(
            name=name or out.name, config=cfg.name,
            body=BodySpec(net.body.name, net.body.num_vertices, 73, body_arrays_sha256(net.body)),
            outputs=_output_spec(net), preprocessing=Preprocessing(),
            camera={
                "focal_px_at_body_input": FOCAL_PX256, "body_input_px": INPUT_PX,
                "principal_point": "centre of the crop", "depth_scale": CAMERA_DEPTH_SCALE,
                "projection": "x_px256 = (X + t_x) / (Z + t_z) * 1000 + 128, likewise y",
                "to_original_image": "with the crop box (x0, y0, side s px): focal = 1000 * s / 256, "
                                     "principal = (x0 + s / 2, y0 + s / 2); camera-frame points are (X, Y, Z) + t",
            },
            precision=precision,
            catalog={"folder": "objects", "objects": catalog.names, "sha256": catalog.sha256(),
                     "source": str(catalog_dir) if catalog_dir else "shipped procedural catalog"},
            extras={k: k for k in (extras or {})})
        manifest = dict(
            spec.to_manifest(),
            configuration={k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()},
            provenance=dict({"trained": False}, **(provenance or {})),
            export=dict(report, gmacs=round(count_gmacs(net), 2), opset=OPSET, torch=torch.__version__))
        manifest = json.loads(write_manifest(tmp, manifest).read_text())
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return manifest


def _output_spec(net) -> dict:
    v = net.body.num_vertices
    shapes = {"human_vertices": ["B", v, 3], "human_joints": ["B", 73, 3], "object_keypoints_refined": ["B", 64, 3],
              "object_rotation": ["B", 3, 3], "object_translation": ["B", 3], "camera_translation": ["B", 3],
              "hand_boxes_px256": ["B", 2, 4], "betas": ["B", 10], "pose6d": ["B", 52, 6]}
    return {k: {"shape": shapes[k], "dtype": "float32"} for k in OUTPUTS}


def export_arguments(p) -> None:
    """``hoitg export``'s flags (hoitg/cli.py lists the command)."""
    from hoitg.core.common.cli_args import model_args

    model_args(p)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--checkpoint", help="a training checkpoint (.pt)")
    g.add_argument("--random-init", action="store_true", help="export random weights (trained: false)")
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument("--precision", default="fp32", choices=["fp32", "fp16w", "fp16", "int8"],
                   help="fp16w: fp16 weights, fp32 arithmetic (half the size, near-fp32 accuracy)")
    p.add_argument("--catalog", help="object catalog folder to bundle (default: the shipped one)")
    p.add_argument("--seed", type=int, default=0, help="seed of --random-init")
    p.add_argument("--no-parity", action="store_true", help="skip the onnxruntime-vs-torch parity check")
    p.add_argument("--baseline-data", help="training data folder: store its mean human mesh and object poses "
                                           "(baseline.npz, for 'hoitg evaluate --baseline mean')")
    p.add_argument("--metrics", help="a JSON file of evaluation metrics to record in the manifest's provenance")
    p.add_argument("--segmenter", help="a segmenter checkpoint ('hoitg train-segmenter') to add as segmenter.onnx")


def export_cli(args) -> int:
    from hoitg.model.network.hoi_tg import build_network

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    torch.manual_seed(args.seed)
    net = build_network(args.config, args.body, args.smplh_dir)
    provenance = {"trained": False, "init": f"random, seed {args.seed}"}
    if args.checkpoint:
        from hoitg.core.bundle.bundle import sha256_file

        ckpt = load_checkpoint_into(net, Path(args.checkpoint))
        provenance = dict(ckpt.get("provenance", {}), trained=True, checkpoint=Path(args.checkpoint).name,
                          checkpoint_sha256=sha256_file(Path(args.checkpoint)),
                          steps=ckpt.get("state", {}).get("step"))
    if args.metrics:
        provenance["metrics"] = json.loads(Path(args.metrics).read_text())
    extras = {}
    if args.baseline_data:
        from hoitg.model.training.baseline import mean_baseline

        extras["baseline.npz"] = mean_baseline(Path(args.baseline_data), body=net.body)
    log.info("exporting %s/%s (%s) to %s", args.config, net.body.name, args.precision, args.out)
    m = write_bundle(net, Path(args.out), args.precision, args.catalog, provenance, check_parity=not args.no_parity,
                     extras=extras)
    res = {"bundle": str(args.out), "precision": args.precision, **m["export"]}
    if args.segmenter:
        from hoitg.model.training.segmenter import export_segmenter

        res["segmenter"] = {k: v for k, v in export_segmenter(Path(args.segmenter), Path(args.out)).items()
                            if k in ("input_size", "parity_max_abs_logit")}
    res["probe"] = add_probe_set(Path(args.out))
    print(json.dumps(res, indent=2))
    return 0


def add_probe_set(out: Path) -> str:
    """The bundle's probe set (hoitg.model.export.probe_set), written after the export; a failure
    leaves the bundle without one (the runtime choice then falls back to noise photos) and says so."""
    from hoitg.model.export.probe_set import write_probe_set

    try:
        return f"{len(write_probe_set(out)['crops'])} crops in probe/"
    except Exception as e:  # the bundle itself is complete: say what is missing and how to add it
        log.warning("no probe set written (%s): add one with 'hoitg export-probe --export %s'", e, out)
        return f"not written: {e}"
