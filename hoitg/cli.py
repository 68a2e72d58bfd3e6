"""The ``hoitg`` command line: one entry point, one sub-command per job.

Sub-commands that need torch (info, export, bench) import it lazily, so the
serving install (no torch) runs ``objects`` and ``serve``.
"""
from __future__ import annotations

import argparse
import json
import sys

from hoitg import __version__


def _objects(args) -> int:
    from hoitg.core.catalog import load_catalog

    cat = load_catalog(args.catalog)
    rows = [{"id": i, "name": o.name, "keypoints": int(len(o.keypoints)), "vertices": int(len(o.vertices)),
             "faces": int(len(o.faces)), "extents_m": [round(e, 4) for e in o.extents]}
            for i, o in enumerate(cat.objects)]
    if args.json:
        print(json.dumps({"catalog": str(cat.root), "objects": rows}, indent=2))
    else:
        print(f"catalog: {cat.root}")
        print(f"{'id':>3}  {'name':<18}{'kps':>4}{'verts':>7}  extents (m)")
        for r in rows:
            print(f"{r['id']:>3}  {r['name']:<18}{r['keypoints']:>4}{r['vertices']:>7}  "
                  + " x ".join(f"{e:.2f}" for e in r["extents_m"]))
    return 0


def _info(args) -> int:
    if args.export:
        from hoitg.core.bundle import Bundle, describe_bundle

        out = describe_bundle(Bundle.load(args.export))
        print(json.dumps(out, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in out.items()))
        return 0
    from hoitg.model.network.hoi_tg import describe

    out = describe(args.config, args.body, args.smplh_dir)
    print(json.dumps(out, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in out.items()))
    return 0


def _lazy(module: str, func: str):
    """A sub-command whose code (and torch, for the model side) is imported only when it runs."""

    def run(args) -> int:
        import importlib

        return getattr(importlib.import_module(module), func)(args)

    return run


_export = _lazy("hoitg.model.export.export", "export_cli")
_bench = _lazy("hoitg.model.export.bench", "bench_cli")
_synth = _lazy("hoitg.model.data.synth", "synth_cli")
_train = _lazy("hoitg.model.training.train", "train_cli")
_evaluate = _lazy("hoitg.model.training.evaluate", "evaluate_cli")
_score = _lazy("hoitg.model.training.evaluate", "score_cli")
_bench_service = _lazy("hoitg.service.bench", "bench_service_cli")
_batch = _lazy("hoitg.service.batch", "batch_cli")
_predict = _lazy("hoitg.service.batch", "predict_cli")
_import_official = _lazy("hoitg.model.export.import_official", "import_cli")
_serve = _lazy("hoitg.service.app", "serve_cli")
_behave = _lazy("hoitg.model.data.behave", "behave_cli")
_intercap = _lazy("hoitg.model.data.annotations", "intercap_cli")
_train_segmenter = _lazy("hoitg.model.training.segmenter", "train_cli")
_export_segmenter = _lazy("hoitg.model.training.segmenter", "export_cli")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="hoitg",
        description="HOI-TG: 3D human-object interaction from one image. Train, export to ONNX, serve.",
        epilog="Run 'hoitg COMMAND --help' for the options of each command.")
    ap.add_argument("--version", action="version", version=f"hoitg {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    _add = sub.add_parser

    def add_parser(name, **kw):  # every command's help shows its defaults
        return _add(name, formatter_class=argparse.ArgumentDefaultsHelpFormatter, **kw)

    sub.add_parser = add_parser

    p = sub.add_parser("objects", help="list the object catalog (names, ids, keypoints, sizes)")
    p.add_argument("--catalog", help="a folder with _info.json (default: the shipped procedural catalog)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_objects)

    def seg_args(p):
        g = p.add_argument_group("masks for requests that send none (docs/SERVICE.md)")
        g.add_argument("--segmenter", help="an external ONNX instance segmenter with Detectron2-style outputs "
                       "(boxes, classes, scores, masks), tried before the bundle's own (HOITG_SEGMENTER)")
        g.add_argument("--segmenter-config", help="JSON describing its input and outputs (HOITG_SEGMENTER_CONFIG)")
        g.add_argument("--no-bundled-segmenter", action="store_true",
                       help="do not use the bundle's segmenter.onnx (the object's U-Net)")
        g.add_argument("--no-person-model", action="store_true",
                       help="do not use the bundle's person model (BlazePose): without it the U-Net, trained on "
                            "renders only, makes the person's mask and a photo without a person is not refused")

    def model_args(p):
        p.add_argument("--config", default="lite", help="network configuration: paper or lite (default lite)")
        p.add_argument("--body", default="anny", choices=["anny", "smplh"], help="body model (default anny)")
        p.add_argument("--smplh-dir", help="folder with SMPLH_NEUTRAL.pkl/.npz (smplh without it: structure-only)")

    p = sub.add_parser("info", help="parameter counts, token counts and GMACs of a configuration, or what a bundle "
                       "was made from (--export)")
    model_args(p)
    p.add_argument("--export", help="a bundle folder: print its configuration, body (arrays' SHA-256), catalog, "
                   "preprocessing, precision and provenance instead (no torch needed)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_info)

    p = sub.add_parser("export", help="export a network to an ONNX bundle (model.onnx + manifest.json + assets)")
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
    p.set_defaults(func=_export)

    p = sub.add_parser("bench", help="time the network on every available runtime")
    model_args(p)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--checkpoint", help="a training checkpoint's weights (without it and --export: random weights)")
    g.add_argument("--export", help="a bundle: its own model.onnx on ort, openvino, openvino-bf16 (deviation from "
                                    "onnxruntime fp32 and Chamfer distances on synthetic scenes made on the fly)")
    p.add_argument("--batch", default="1", help="comma-separated batch sizes, e.g. 1,4")
    p.add_argument("--runs", type=int, default=5, help="timed runs per runtime (median reported)")
    p.add_argument("--runtimes", help="comma-separated subset: torch-fp32,torch-bf16,ort-fp32,ort-fp16w,ort-fp16,ort-int8,"
                                      "ort-openvino,openvino (with --export: ort,openvino,openvino-bf16)")
    p.add_argument("--threads", type=int, default=0, help="intra-op threads (0 = all cores)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_bench)

    p = sub.add_parser("synth", help="render synthetic human-object scenes with ground truth (Anny + catalog)")
    p.add_argument("--n", type=int, required=True, help="number of samples (existing ones are kept: resumable)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="sample i is made from the seed (S, i)")
    p.add_argument("--objects", nargs="+", help="restrict to these catalog names")
    p.add_argument("--workers", type=int, default=2, help="parallel processes")
    p.add_argument("--catalog", help="object catalog folder (default: the shipped one)")
    p.add_argument("--appearance", default="on", choices=["on", "off"],
                   help="on (default): textured/photo backgrounds and floors, skin/cloth/object colours and "
                        "textures, lighting, blur, noise, white balance, JPEG quality vary; off: the flat renders "
                        "of earlier data. The geometry of a seed is the same either way")
    p.set_defaults(func=_synth)

    p = sub.add_parser("behave", help="convert a BEHAVE copy into training samples (the 'hoitg synth' format)",
                       description="Read BEHAVE's release layout (sequences/, calibs/, split.json; masks "
                                   "k*.person_mask.jpg / k*.obj_rend_mask.jpg; SMPL-H and object fits) and write "
                                   "samples that 'hoitg train' and 'hoitg evaluate' read (docs/DATA.md).")
    p.add_argument("--root", required=True, help="the BEHAVE folder (with --annotations: the folder the annotation "
                   "file's file_name entries are relative to)")
    p.add_argument("--smplh-dir", "--smplh", dest="smplh_dir", required=True,
                   help="folder holding SMPLH_NEUTRAL.pkl/.npz (licensed; not shipped)")
    p.add_argument("--annotations", help="a CONTHO-style COCO annotation file (data/base_data/annotations/"
                   "behave_{train,test}.json) to read instead of the raw release layout")
    p.add_argument("--out", required=True)
    p.add_argument("--split", help="train or test: the sequences of split.json")
    p.add_argument("--kinects", default="1", help="cameras to use, e.g. 0,1,2,3 (default 1)")
    p.add_argument("--every", type=int, default=1, help="every Nth frame")
    p.add_argument("--limit", type=int, help="at most N samples")
    p.add_argument("--catalog", help="object templates (_info.json folder), BEHAVE's for real fits")
    p.add_argument("--image-long-side", type=int, default=640, help="downscale photos to this (0: keep)")
    p.set_defaults(func=_behave)

    p = sub.add_parser("intercap", help="convert InterCap (CONTHO-style annotation file) into training samples",
                       description="Read a CONTHO-style COCO annotation file (data/base_data/annotations/"
                                   "intercap_{train,test}.json: images with cam_param, annotations with smpl_param "
                                   "and obj_param) and its photos (color/<n>.jpg, masks mask/<n>_human.png and "
                                   "mask/<n>_object.png) and write 'hoitg synth'-format samples (docs/DATA.md).")
    p.add_argument("--root", required=True, help="the folder the annotation file's file_name entries are relative to")
    p.add_argument("--annotations", required=True, help="intercap_train.json or intercap_test.json")
    p.add_argument("--smplh-dir", required=True, help="folder holding SMPLH_NEUTRAL.pkl/.npz (licensed; not shipped)")
    p.add_argument("--out", required=True)
    p.add_argument("--catalog", help="InterCap's object templates (_info.json folder); required for its objects")
    p.add_argument("--limit", type=int, help="at most N samples")
    p.add_argument("--image-long-side", type=int, default=640, help="downscale photos to this (0: keep)")
    p.set_defaults(func=_intercap)

    p = sub.add_parser("train", help="train a configuration on a synthetic data folder")
    p.add_argument("--config", default="lite", help="paper or lite (default lite)")
    p.add_argument("--body", default="anny", choices=["anny", "smplh"])
    p.add_argument("--smplh-dir", help="with --body smplh (required): folder holding SMPLH_NEUTRAL.pkl/.npz")
    p.add_argument("--catalog", help="object templates (_info.json folder): BEHAVE's or InterCap's for converted "
                   "data (default: the shipped procedural catalog)")
    p.add_argument("--data", required=True, help="a 'hoitg synth' folder")
    p.add_argument("--out", required=True, help="run folder: log.csv, last.pt, best.pt, summary.json")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--val-fraction", type=float, default=0.05, help="held-out share of the folder for validation")
    p.add_argument("--workers", type=int, default=1, help="data-loading processes")
    p.add_argument("--resume", help="a checkpoint (last.pt) to continue from, optimizer state included")
    p.add_argument("--init", help="start from the weights of this checkpoint (fine-tune) with a new optimizer and "
                   "schedule; ignored with --resume")
    p.add_argument("--max-steps", type=int)
    p.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this long")
    p.add_argument("--ckpt-every", type=int, default=200)
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"],
                   help="auto: bf16 autocast where the CPU has bf16 kernels, else fp32")
    p.add_argument("--threads", type=int, default=0)
    p.set_defaults(func=_train)

    p = sub.add_parser("train-segmenter", help="train the bundled segmenter (photo + object -> human/object masks)",
                       description="Train the small U-Net segmenter on a 'hoitg synth' folder for a time budget "
                                   "(or --max-steps); writes OUT/segmenter.pt, log.csv, summary.json (mask IoU "
                                   "on --val-data). Add it to a bundle with 'hoitg export-segmenter'.")
    p.add_argument("--data", required=True, nargs="+", help="one or more 'hoitg synth' folders (pooled)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--val-data", help="a held-out 'hoitg synth' folder: mask IoU on its first 200 samples")
    p.add_argument("--init", help="fine-tune from this segmenter.pt instead of starting from scratch")
    p.add_argument("--minutes", type=float, default=20.0, help="training time budget (cosine schedule over it)")
    p.add_argument("--max-steps", type=int, help="a step budget instead of --minutes")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-person-input", action="store_true",
                   help="the earlier 3-channel segmenter (by default the person's mask is a fourth input channel, "
                        "perturbed in training like a person model's)")
    p.set_defaults(func=_train_segmenter)

    p = sub.add_parser("export-segmenter", help="add a trained segmenter to an export bundle (segmenter.onnx)")
    p.add_argument("--checkpoint", required=True, help="segmenter.pt from 'hoitg train-segmenter'")
    p.add_argument("--export", required=True, help="the bundle folder; its manifest is re-written")
    p.set_defaults(func=_export_segmenter)

    p = sub.add_parser("evaluate", help="the paper's metrics (CD human/object, contact P/R) on a data folder")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--export", help="a bundle, run with onnxruntime")
    g.add_argument("--checkpoint", help="a training checkpoint, run with torch (with --config/--body)")
    p.add_argument("--data", required=True, help="a 'hoitg synth' folder")
    p.add_argument("--config", default="lite")
    p.add_argument("--body", default="anny", choices=["anny", "smplh"])
    p.add_argument("--smplh-dir", help="with --body smplh (required): folder holding SMPLH_NEUTRAL.pkl/.npz")
    p.add_argument("--contact-on", default="vertices", choices=["vertices", "surface"],
                   help="contact to the predicted object's vertices (the reference's protocol) or to 6000 "
                        "samples of its surface (for coarse object meshes)")
    p.add_argument("--refine", default="none", choices=["none", "object", "human", "pose", "all"],
                   help="with --export: fit each answer to the masks used, as the service does (default none: "
                        "the network's answer); silhouette_iou_* report the agreement either way")
    p.add_argument("--camera", default="virtual", choices=["virtual", "scene"],
                   help="the answer's camera: the crop's virtual one, or the scene's own intrinsics (K), which "
                        "adds pelvis_error_cm and object_translation_error_abs_cm in the photo's camera")
    p.add_argument("--landmarks", default="auto", choices=["auto", "person", "simulated", "none"],
                   help="the 2D landmarks for the human and pose fits and for landmark_error_px: auto (the person "
                        "model's where the refinement uses landmarks, as the service), person (run it always), simulated (the scene's "
                        "ground-truth joints, 2D with 2 px and 3D with 2 cm noise, 20%% dropped), none (default: %(default)s)")
    p.add_argument("--baseline", choices=["mean"], help="score the bundle's mean human mesh and object pose instead")
    p.add_argument("--masks", default="gt", choices=["gt", "predicted", "none"],
                   help="ground-truth masks, the segmenter's (the bundle's or --segmenter), or none; with --export "
                        "the image goes the service's way (crop from the masks used, whole image without)")
    p.add_argument("--limit", type=int, help="only the first N samples")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--json", action="store_true")
    seg_args(p)
    p.set_defaults(func=_evaluate)

    p = sub.add_parser("score", help="score any method's predictions (npz) against ground truth (npz)")
    p.add_argument("--pred", required=True, help="npz: human_vertices [N,V,3], object_vertices [N,Vo,3]")
    p.add_argument("--gt", required=True, help="npz: the same, with human_faces, object_faces, contacts [N,V]")
    p.add_argument("--contact-on", default="vertices", choices=["vertices", "surface"],
                   help="contact to the predicted object's vertices (the reference's protocol) or to its surface")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_score)

    p = sub.add_parser("bench-service", help="end-to-end latency and throughput of the service vs the bare ORT call")
    p.add_argument("--export", default=None, help="bundle folder (default: the bundled exports/default)")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--clients", default="1,4,16", help="concurrent clients to measure throughput with")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--max-batch", type=int, default=4)
    p.add_argument("--max-wait-ms", type=float, default=5.0)
    p.set_defaults(func=_bench_service)

    p = sub.add_parser("batch", help="reconstruct a folder (demo layout) or a manifest of images",
                       description="Outputs OUT/<name>.json, OUT/<name>.glb and OUT/summary.json. Re-runs skip "
                                   "images whose outputs exist (--overwrite redoes them). Exit code 1 if any image "
                                   "failed, 2 if --strict refused the batch. Ray: --ray for a local Ray, --ray "
                                   "ADDRESS (e.g. ray://head:10001 or auto) for a cluster.")
    p.add_argument("--input", required=True, help="a folder with img/ [mask_h/ mask_o/ bbox/ obj_name/], or a .jsonl/.csv "
                                                  "manifest (columns: image, object, human_mask, object_mask, bbox, instances, name)")
    p.add_argument("--out", required=True)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--server", help="URL of a running 'hoitg serve'")
    g.add_argument("--export", help="run this bundle in-process (default: the bundled one)")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run on Ray Data (local Ray without ADDRESS) with --export's bundle")
    p.add_argument("--object", help="object for rows that do not name one")
    p.add_argument("--concurrency", type=int, default=4, help="parallel requests to the server")
    p.add_argument("--retries", type=int, default=5, help="retries on 503 / connection errors (not on 4xx)")
    p.add_argument("--batch-size", type=int, default=4, help="images per ORT call (in-process and Ray)")
    p.add_argument("--actors", type=int, default=2, help="Ray actors (one ORT session each)")
    p.add_argument("--threads", type=int, default=0, help="ORT threads in-process")
    p.add_argument("--overwrite", action="store_true", help="redo images whose outputs exist")
    p.add_argument("--strict", action="store_true", help="refuse the whole batch if any row is invalid")
    p.add_argument("--refine", choices=["none", "object", "human", "pose", "all"],
                   help="fit the answers to the masks after the network (default all; with --server: the server's)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--runtime", default="ort", choices=["auto", "ort", "openvino", "openvino-bf16"],
                   help="with --export or --ray: the inference runtime (auto: the fastest here within 1 mm of "
                        "onnxruntime fp32, as 'hoitg serve')")
    seg_args(p)
    p.set_defaults(func=_batch)

    p = sub.add_parser("predict", help="one image: JSON, GLB and an overlay PNG of both meshes on the photo")
    p.add_argument("--image", required=True)
    p.add_argument("--object", required=True)
    p.add_argument("--human-mask")
    p.add_argument("--object-mask")
    p.add_argument("--instances", help="a JSON file of Detectron2/COCO-style instances")
    p.add_argument("--bbox", help="[x, y, w, h]")
    p.add_argument("--object-box", help="[x, y, w, h] around the object: its mask is cut out by GrabCut "
                   "when no object mask is given")
    p.add_argument("--refine", choices=["none", "object", "human", "pose", "all"],
                   help="fit the answer to the masks after the network (default all; with --server: the server's)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--server")
    g.add_argument("--export")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--out", required=True, help="folder for <name>.json, <name>.glb and <name>_overlay.png")
    p.add_argument("--json", action="store_true", help="print the whole JSON answer instead of a one-line summary")
    seg_args(p)
    p.set_defaults(func=_predict)

    p = sub.add_parser("import-official", help="import the released HOI-TG BEHAVE checkpoint into a bundle",
                       description="Maps every tensor of the reference layout onto the paper configuration "
                                   "(shapes asserted, never-called layers dropped and listed) and writes a normal "
                                   "bundle. The files are yours, under their licences; nothing is downloaded.")
    p.add_argument("--checkpoint", required=True, help="the released .pth.tar (model_state_dict inside, or bare)")
    p.add_argument("--smplh-dir", required=True, help="folder of SMPLH_NEUTRAL.pkl/.npz (or its parent)")
    p.add_argument("--base-data", required=True, help="the reference's data/base_data folder")
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument("--precision", default="fp32", choices=["fp32", "fp16", "int8"])
    p.add_argument("--no-parity", action="store_true")
    p.set_defaults(func=_import_official)

    p = sub.add_parser("serve", help="start the HTTP service on an export bundle")
    p.add_argument("--export", help="bundle folder (default: the bundled exports/default)")
    p.add_argument("--host", help="bind address (default 127.0.0.1; HOITG_HOST)")
    p.add_argument("--port", type=int, help="port (default 8000; HOITG_PORT)")
    p.add_argument("--threads", type=int, help="onnxruntime intra-op threads")
    p.add_argument("--max-batch", type=int)
    p.add_argument("--max-wait-ms", type=float)
    p.add_argument("--queue-size", type=int)
    p.add_argument("--refine", choices=["none", "object", "human", "pose", "all"],
                   help="default refinement of answers (HOITG_REFINE; a request's refine overrides it): all")
    p.add_argument("--log-format", choices=["text", "json"], help="log lines as text or one JSON object each "
                   "(HOITG_LOG_FORMAT; default text)")
    p.add_argument("--runtime", choices=["auto", "ort", "openvino", "openvino-bf16"],
                   help="inference runtime (HOITG_RUNTIME; default auto: the fastest here within 1 mm of "
                        "onnxruntime fp32 on the bundle's probe inputs, reported in /readyz)")
    p.add_argument("--allow-deviation", action="store_true",
                   help="run an explicit --runtime even when it deviates from onnxruntime fp32 beyond the tolerance")
    seg_args(p)
    p.set_defaults(func=_serve)
    return ap


TRAIN_ONLY = ("torch", "onnx", "onnxscript", "smplx", "fast_simplification", "rtree", "skimage", "tflite")


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not getattr(args, "func", None):
        ap.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ModuleNotFoundError as e:
        if (e.name or "").split(".")[0] in TRAIN_ONLY:
            print(f"hoitg {args.command}: needs {e.name}, which the base install (serving) leaves out: install the "
                  "train extra with  pip install torch==2.13.0 && pip install -e '.[train]'", file=sys.stderr)
            return 2
        raise
    except (FileNotFoundError, ValueError, KeyError, ConnectionError) as e:
        print(f"hoitg {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
