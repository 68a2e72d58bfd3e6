"""Mask IoU of each rung of the mask chain on held-out synthetic scenes (docs/SERVICE.md, "Masks").

usage: python scripts/mask_rungs.py DATA [--export BUNDLE] [--segmenter SEG.onnx] [--limit N] [--json]

Per scene (the photo and its true masks): the person model's person mask (and how often it finds
the person); the bundled U-Net's person and object masks, given no person (zeros), the true
person mask and the person model's; GrabCut in the object's true box (10% margin) with the true
person mask and with the person model's as background. Prints mean IoU (0 where a rung finds
nothing) and the share of scenes where it finds something.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data")
    ap.add_argument("--export", default=None, help="bundle (default: the shipped one)")
    ap.add_argument("--segmenter", help="another segmenter.onnx to score in place of the bundle's")
    ap.add_argument("--limit", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.runtime.machine import cpu_info
    from hoitg.model.data.dataset import SynthDataset
    from hoitg.model.training.segmenter import iou
    from hoitg.core.masks.person import PersonModel
    from hoitg.core.common.work_grid import mask_box
    from hoitg.core.masks.segment import BundledSegmenter, grabcut_object
    from hoitg.service.settings import default_export_dir

    b = Bundle.load(args.export or default_export_dir())
    meta = dict(b.manifest["segmenter"])
    seg_path = b.path("segmenter")
    if args.segmenter:
        seg_path = Path(args.segmenter)
        from hoitg.core.runtime.onnx_session import open_session

        meta["person_mask_input"] = any(i.name == "human_mask" for i in open_session(seg_path).get_inputs())
    unet = BundledSegmenter(seg_path, meta, args.threads)
    pmf = b.manifest.get("person_model", {}).get("files")
    pm = PersonModel(b.root / pmf["detector"], b.root / pmf["landmarks"], args.threads) if pmf else None
    ds = SynthDataset(Path(args.data))
    n = min(args.limit, len(ds))
    rows = {k: [] for k in ("person_model", "unet_person", "unet_object_no_person", "unet_object_true_person",
                            "unet_object_model_person", "grabcut_true_person", "grabcut_model_person")}
    found = {k: 0 for k in rows}
    t = {"person_model": [], "unet": [], "grabcut": []}

    def add(key, pred, gt):
        rows[key].append(iou(pred if pred is not None else np.zeros_like(gt), gt))
        found[key] += pred is not None

    for i in range(n):
        img, hm, om, _ = ds.load_raw(i)
        oid = int(np.load(ds.files[i])["object_id"])
        if hm is None or om is None:
            continue
        t0 = time.perf_counter()
        pr = pm.run(img) if pm else None
        t["person_model"].append(time.perf_counter() - t0)
        pmask = pr.mask if pr is not None and pr.mask.any() else None
        add("person_model", pmask, hm)
        t0 = time.perf_counter()
        masks, _ = unet.run(img, oid, None)
        t["unet"].append(time.perf_counter() - t0)
        add("unet_person", masks[0], hm)
        add("unet_object_no_person", masks[1], om)
        if unet.person_input:
            add("unet_object_true_person", unet.run(img, oid, hm)[0][1], om)
            add("unet_object_model_person", unet.run(img, oid, pmask)[0][1], om)
        x, y, w, h = mask_box(om)
        box = [x - 0.1 * w, y - 0.1 * h, 1.2 * w, 1.2 * h]
        t0 = time.perf_counter()
        add("grabcut_true_person", (grabcut_object(img, box, hm) or [None])[0], om)
        t["grabcut"].append(time.perf_counter() - t0)
        add("grabcut_model_person", (grabcut_object(img, box, pmask) or [None])[0], om)
    res = {"data": args.data, "scenes": len(rows["person_model"]), "segmenter": str(seg_path), "cpu": cpu_info(),
           "mean_iou": {k: round(float(np.mean(v)), 3) for k, v in rows.items() if v},
           "found_share": {k: round(found[k] / max(1, len(v)), 3) for k, v in rows.items() if v},
           "median_ms": {k: round(1000 * float(np.median(v)), 1) for k, v in t.items() if v}}
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{res['scenes']} scenes of {args.data}; {res['cpu']['cpu']} ({', '.join(res['cpu']['isa'])})")
        print(f"{'rung':<28}{'mean IoU':>9}{'found':>8}")
        for k, v in res["mean_iou"].items():
            print(f"{k:<28}{v:>9.3f}{res['found_share'][k]:>8.2f}")
        print("median ms:", res["median_ms"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
