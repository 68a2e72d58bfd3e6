"""``hoitg bench``: time the network on every runtime available here.

Runtimes: torch-fp32, torch-bf16 (autocast), ort-fp32, ort-fp16w (fp16 weights, fp32
arithmetic), ort-fp16, ort-int8 (dynamic
quantization of MatMul/Gemm), ort-openvino (when onnxruntime-openvino is installed) and
openvino (the OpenVINO runtime on the same ONNX file, when ``openvino`` is installed).
Each: warm-up excluded, median of N runs, images/s, achieved GFLOP/s, and the vertex
deviation from torch-fp32 on the same input (mean and max, mm).
"""
from __future__ import annotations

import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hoitg.core.bundle.bundle import INPUTS
from hoitg.core.runtime.runtime import RUNTIMES

ALL_RUNTIMES = ["torch-fp32", "torch-bf16", "ort-fp32", "ort-fp16w", "ort-fp16", "ort-int8", "ort-openvino", "openvino"]


def machine_info() -> dict:
    from hoitg.core.runtime.machine import cpu_info

    info = cpu_info()
    return {"cpu": info["cpu"], "isa": info["isa"], "threads": torch.get_num_threads(), "torch": torch.__version__,
            "python": platform.python_version()}


def matmul_peak_gflops(dtype=torch.float32, n: int = 1024, runs: int = 3) -> float:
    a = torch.randn(n, n, dtype=dtype)
    a @ a
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        a @ a
        times.append(time.perf_counter() - t)
    return 2 * n ** 3 / min(times) / 1e9


def _timed(fn, runs: int) -> tuple[float, object]:
    out = fn()  # warm-up
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def _ort(path: Path, threads: int, providers=None):
    from hoitg.core.runtime.onnx_session import open_session

    return open_session(path, threads, providers=providers)


def bench(net, batches=(1,), runs: int = 5, runtimes=None, threads: int = 0, onnx_path: Path | None = None) -> dict:
    from hoitg.model.export.export import export_onnx
    from hoitg.model.network.hoi_tg import count_gmacs, example_inputs

    if threads:
        torch.set_num_threads(threads)
    net = net.eval()
    runtimes = runtimes or ALL_RUNTIMES
    tmp = Path(tempfile.mkdtemp(prefix="hoitg-bench-"))
    fp32 = onnx_path or export_onnx(net, tmp / "fp32.onnx")
    paths = {"ort-fp32": fp32}
    gmacs = count_gmacs(net)
    results, skipped = [], {}
    for batch in batches:
        inputs = example_inputs(net, batch, seed=11)
        feed = {k: v.numpy() for k, v in zip(INPUTS, inputs)}
        with torch.no_grad():
            ref = net(*inputs)["human_vertices"].numpy().astype(np.float64)
        for rt in runtimes:
            try:
                fn = _runner(rt, net, inputs, feed, paths, fp32, tmp, threads)
            except _Skip as e:
                skipped[rt] = str(e)
                continue
            med, out = _timed(fn, runs)
            dev = np.linalg.norm(np.asarray(out, np.float64) - ref, axis=-1) * 1000
            results.append({"runtime": rt, "batch": batch, "median_ms": round(med * 1000, 1),
                            "images_per_s": round(batch / med, 2),
                            "gflops": round(2 * gmacs * batch / med, 1),
                            "mean_vertex_dev_mm": round(float(dev.mean()), 4),
                            "max_vertex_dev_mm": round(float(dev.max()), 4)})
    return {"config": net.cfg.name, "body": net.body.name, "gmacs": round(gmacs, 2), "results": results,
            "skipped": skipped, "machine": dict(machine_info(), matmul_fp32_gflops=round(matmul_peak_gflops(), 1))}


class _Skip(Exception):
    pass


def _runner(rt, net, inputs, feed, paths, fp32, tmp, threads):
    from hoitg.model.export.export import quantize

    if rt == "torch-fp32":
        def fn():
            with torch.no_grad():
                return net(*inputs)["human_vertices"].numpy()
        return fn
    if rt == "torch-bf16":
        isa = machine_info()["isa"]
        if not any(f in isa for f in ("avx512_bf16", "amx_bf16", "avx512f")):
            raise _Skip("no AVX-512/AMX on this CPU: torch's bf16 kernels fall back to scalar code (~1000x slower)")

        def fn():
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                return net(*inputs)["human_vertices"].float().numpy()
        return fn
    if rt in ("ort-fp16", "ort-fp16w", "ort-int8"):
        prec = rt.split("-")[1]
        if rt not in paths:
            paths[rt] = quantize(fp32, tmp / f"{prec}.onnx", prec)
        sess = _ort(paths[rt], threads)
        return lambda: sess.run(["human_vertices"], feed)[0]
    if rt == "ort-fp32":
        sess = _ort(fp32, threads)
        return lambda: sess.run(["human_vertices"], feed)[0]
    if rt == "ort-openvino":
        import onnxruntime as ort

        if "OpenVINOExecutionProvider" not in ort.get_available_providers():
            raise _Skip("onnxruntime-openvino is not installed (pip install -e '.[openvino]')")
        sess = _ort(fp32, threads, ["OpenVINOExecutionProvider"])
        return lambda: sess.run(["human_vertices"], feed)[0]
    if rt == "openvino":
        try:
            import openvino as ov
        except ImportError:
            raise _Skip("openvino is not installed (pip install openvino)")
        core = ov.Core()
        cfg = {"INFERENCE_NUM_THREADS": threads} if threads else {}
        compiled = core.compile_model(str(fp32), "CPU", cfg)
        out_port = compiled.output("human_vertices")
        req = compiled.create_infer_request()
        return lambda: req.infer(feed)[out_port]
    raise _Skip(f"unknown runtime {rt}")


def format_table(report: dict) -> str:
    lines = [f"{report['config']} / {report['body']}: {report['gmacs']} GMAC per image; "
             f"machine {report['machine']['cpu']} ({', '.join(report['machine']['isa'])}), "
             f"{report['machine']['threads']} threads, fp32 matmul peak {report['machine']['matmul_fp32_gflops']} GFLOP/s",
             "| runtime | batch | median ms | images/s | GFLOP/s | mean dev mm | max dev mm |",
             "|---|---|---|---|---|---|---|"]
    for r in report["results"]:
        lines.append(f"| {r['runtime']} | {r['batch']} | {r['median_ms']} | {r['images_per_s']} | {r['gflops']} | "
                     f"{r['mean_vertex_dev_mm']} | {r['max_vertex_dev_mm']} |")
    for k, v in report["skipped"].items():
        lines.append(f"| {k} | skipped: {v} | | | | | |")
    return "\n".join(lines)


# the runtimes the service can run a bundle on, onnxruntime first: the reference
BUNDLE_RUNTIMES = tuple(r for r in RUNTIMES if r != "auto")


def bench_bundle(export: Path, batches=(1,), runs: int = 7, threads: int = 0, scenes: int = 6,
                 runtimes=BUNDLE_RUNTIMES) -> dict:
    """A bundle's own ONNX on every runtime here: median ms per batch size, and on crops of
    ``scenes`` synthetic scenes made on the fly (their ground-truth masks, the service's
    preprocessing) the mean vertex / object-keypoint deviation from onnxruntime fp32 of the same
    file and the Chamfer distances (human, object) against the scenes' ground truth."""
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.common.geometry import axis_angle_to_matrix
    from hoitg.model.body import load_body_model
    from hoitg.model.data.dataset import SynthDataset
    from hoitg.model.training.evaluate import score_one
    from hoitg.model.data.synth import synthesize
    from hoitg.core.crop.crop import prepare
    from hoitg.core.answer.results import build_result
    from hoitg.core.runtime.runtime import make_engine, network_feeds

    bundle = Bundle.load(export)
    tmp = Path(tempfile.mkdtemp(prefix="hoitg-bench-scenes-"))
    synthesize(scenes, tmp, seed=0, workers=1)
    ds = SynthDataset(tmp)
    body = load_body_model(bundle.spec.body.model, real=True)
    items = []
    for i in range(len(ds)):
        img, hm, om, gt = ds.load_raw(i)
        prep = prepare(img, hm, om, pre=bundle.preprocessing)
        oid = int(gt["object_id"])
        with torch.no_grad():
            gv = body(torch.from_numpy(gt["betas"][None].astype(np.float32)),
                      torch.from_numpy(axis_angle_to_matrix(gt["pose"])[None].astype(np.float32)))["vertices"][0]
        tmpl = bundle.catalog.objects[oid]
        items.append((prep, oid, gt, gv.numpy().astype(np.float64) + gt["pelvis_cam"],
                      tmpl.vertices @ gt["object_rotation"].T + gt["object_translation"]))
    results, skipped, ref = [], {}, None
    for name in runtimes:
        try:
            eng = make_engine(name, bundle, threads)
        except Exception as e:
            skipped[name] = str(e).splitlines()[0][:200]
            continue
        outs, cds = [], []
        for prep, oid, gt, gv, go in items:
            o = dict(zip(eng.output_names, eng.run(network_feeds(bundle, prep.crop[None], [oid]))))
            outs.append(o)
            res = build_result(bundle, prep, {k: v[0] for k, v in o.items()}, oid, {"source": "gt"})
            tm = bundle.catalog.objects[oid]
            cds.append(score_one(res.human_vertices, gv, bundle.faces, res.object_vertices, go, tm.faces, None, seed=0))
        if ref is None:
            ref = outs
        dv = [np.linalg.norm(o["human_vertices"] - r["human_vertices"], axis=-1).mean() for o, r in zip(outs, ref)]
        dk = [np.linalg.norm(o["object_keypoints_refined"] - r["object_keypoints_refined"], axis=-1).mean()
              for o, r in zip(outs, ref)]
        for batch in batches:
            k = [items[j % len(items)] for j in range(batch)]
            feeds = network_feeds(bundle, np.concatenate([x[0].crop[None] for x in k]), [x[1] for x in k])
            med, _ = _timed(lambda: eng.run(feeds), runs)
            results.append({"runtime": name, "batch": batch, "median_ms": round(med * 1000, 1),
                            "images_per_s": round(batch / med, 2),
                            "mean_vertex_dev_mm": round(1000 * float(np.mean(dv)), 3),
                            "mean_object_keypoint_dev_mm": round(1000 * float(np.mean(dk)), 3),
                            "cd_human_cm": round(float(np.mean([c["cd_human_cm"] for c in cds])), 3),
                            "cd_object_cm": round(float(np.mean([c["cd_object_cm"] for c in cds])), 3)})
    return {"bundle": str(export), "precision": bundle.manifest.get("precision"), "scenes": len(items),
            "reference": "ort (onnxruntime CPU, the same file)", "results": results, "skipped": skipped,
            "machine": dict(machine_info(), threads=threads or os.cpu_count())}


def format_bundle_table(report: dict) -> str:
    m = report["machine"]
    lines = [f"{report['bundle']} ({report['precision']}), {report['scenes']} synthetic scenes; machine {m['cpu']} "
             f"({', '.join(m['isa'])}), {m['threads']} threads",
             "| runtime | batch | median ms | images/s | mean vertex dev mm | object kp dev mm | CD human cm | CD object cm |",
             "|---|---|---|---|---|---|---|---|"]
    for r in report["results"]:
        lines.append(f"| {r['runtime']} | {r['batch']} | {r['median_ms']} | {r['images_per_s']} | "
                     f"{r['mean_vertex_dev_mm']} | {r['mean_object_keypoint_dev_mm']} | {r['cd_human_cm']} | "
                     f"{r['cd_object_cm']} |")
    for k, v in report["skipped"].items():
        lines.append(f"| {k} | skipped: {v} | | | | | | |")
    return "\n".join(lines)


def bench_arguments(p) -> None:
    """``hoitg bench``'s flags (hoitg/cli.py lists the command)."""
    from hoitg.core.common.cli_args import model_args

    model_args(p)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--checkpoint", help="a training checkpoint's weights (without it and --export: random weights)")
    g.add_argument("--export", help=f"a bundle: its own model.onnx on {', '.join(BUNDLE_RUNTIMES)} (deviation from "
                                    "onnxruntime fp32 and Chamfer distances on synthetic scenes made on the fly)")
    p.add_argument("--batch", default="1", help="comma-separated batch sizes, e.g. 1,4")
    p.add_argument("--runs", type=int, default=5, help="timed runs per runtime (median reported)")
    p.add_argument("--runtimes", help="comma-separated subset: torch-fp32,torch-bf16,ort-fp32,ort-fp16w,ort-fp16,ort-int8,"
                                      f"ort-openvino,openvino (with --export: {','.join(BUNDLE_RUNTIMES)})")
    p.add_argument("--threads", type=int, default=0, help="intra-op threads (0 = all cores)")
    p.add_argument("--json", action="store_true", help="print the table as JSON")


def bench_cli(args) -> int:
    from hoitg.model.export.export import load_checkpoint_into
    from hoitg.model.network.hoi_tg import build_network

    batches = [int(b) for b in str(args.batch).split(",") if b]
    if args.export:  # the bundle's own weights, on the runtimes the service can run
        rts = tuple(args.runtimes.split(",")) if args.runtimes else BUNDLE_RUNTIMES
        report = bench_bundle(Path(args.export), batches, args.runs, args.threads, runtimes=rts)
        print(json.dumps(report, indent=2) if args.json else format_bundle_table(report))
        return 0
    torch.manual_seed(0)
    net = build_network(args.config, args.body, args.smplh_dir)
    onnx_path = None
    if args.checkpoint:
        load_checkpoint_into(net, Path(args.checkpoint))
    runtimes = args.runtimes.split(",") if args.runtimes else None
    report = bench(net, batches, args.runs, runtimes, args.threads, onnx_path)
    print(json.dumps(report, indent=2) if args.json else format_table(report))
    return 0
