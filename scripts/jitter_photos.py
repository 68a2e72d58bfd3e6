"""How stable the answers are: each real-photo case answered as it is and with the network's outputs nudged.

    python scripts/jitter_photos.py --photos ../shared/realphotos [--runs 4] [--noise 1e-6] [--refine all] [--json]

Between CPU kinds (AVX2, AVX-512) onnxruntime's kernels give the same photo network outputs that differ by about
1e-6 (relative); this runs each case (photo and both masks, as ``hoitg evaluate --photos`` sends them) once as it
is and ``--runs`` times with every float output of the network multiplied by (1 + N(0, noise)), seeded per run,
the same masks and landmarks. Per case: each score of ``hoitg evaluate --photos`` (the object's and the person's
mesh-vs-mask IoU, the touching parts' distance, the penetration) as its mean, least and largest over the runs, and
how many nudged runs put the object elsewhere (its rotation more than 5 degrees, modulo the template's symmetry,
or its translation more than 2 cm from the un-nudged answer's: "jumps"). A stable fit has no jumps; the mean over runs is what a user on another
machine can expect, where one run is one draw. Prints the CPU; about 5 s a case a run on 2 cores.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCORES = ("object_mesh_iou", "human_mesh_iou", "contact_cm", "penetration_cm")
JUMP_DEG, JUMP_M = 5.0, 0.02


def nudged(outputs: dict, noise: float, seed: int) -> dict:
    """The network's outputs with every float multiplied by (1 + N(0, noise)); seed 0: as they are."""
    if seed == 0:
        return dict(outputs)
    rng = np.random.default_rng(seed)
    return {k: (v * (1 + rng.normal(0, noise, v.shape))).astype(v.dtype) if np.issubdtype(v.dtype, np.floating)
            else v for k, v in outputs.items()}


def jitter_case(rec, case: Path, runs: int, noise: float) -> dict:
    from types import SimpleNamespace

    from hoitg.core.fit.scoring import score_answer
    from hoitg.core.request.request import Request
    from hoitg.model.training.evaluate import rotation_error_deg
    from hoitg.model.training.photos import _mask

    spec = json.loads((case / "case.json").read_text())
    hm, om = _mask(case / "human_mask.png"), _mask(case / "object_mask.png")
    req = Request(image=(case / "photo.jpg").read_bytes(), object=spec["object"],
                  human_mask=(case / "human_mask.png").read_bytes(), object_mask=(case / "object_mask.png").read_bytes())
    p = rec.prepare(req)
    out = {k: v[0] for k, v in rec.runtime.run(p.prep.crop[None], np.array([p.object_id])).items()}
    rows, base = [], None
    for seed in range(runs + 1):
        t = time.perf_counter()
        res = rec.finish(copy.deepcopy(p), nudged(out, noise, seed))
        ms = (time.perf_counter() - t) * 1000
        score = score_answer(res, hm, om, spec.get("contact", []))
        r, tr = np.asarray(res.rotation, np.float64), np.asarray(res.translation, np.float64)
        base = base or (r, tr)
        # the least angle over the poses that look alike by the template's symmetry (a box turned over is no jump)
        tmpl = SimpleNamespace(vertices=res.object_template_vertices, faces=res.object_faces)
        jump = rotation_error_deg(r, base[0], tmpl) > JUMP_DEG or float(np.abs(tr - base[1]).max()) > JUMP_M
        rows.append({**{k: score.get(k) for k in SCORES}, "jump": bool(jump and seed > 0), "ms": round(ms, 1)})
    summary = {}
    for k in SCORES:
        vals = [r[k] for r in rows if r[k] is not None]
        if vals:
            summary[k] = {"mean": round(float(np.mean(vals)), 4), "min": round(float(np.min(vals)), 4),
                          "max": round(float(np.max(vals)), 4)}
    return {"case": case.name, "object": spec["object"], "runs": rows, "scores": summary,
            "jumps": sum(r["jump"] for r in rows), "nudged_runs": runs}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="See the module's docstring (and docs/SERVICE.md, 'Reproducibility').")
    ap.add_argument("--photos", type=Path, required=True, help="a folder of cases laid out as ../shared/realphotos")
    ap.add_argument("--export", type=Path, default=ROOT / "exports" / "default", help="the bundle (default: the shipped one)")
    ap.add_argument("--runs", type=int, default=4, help="nudged runs per case (besides the one as it is)")
    ap.add_argument("--noise", type=float, default=1e-6, help="relative size of the nudge (default 1e-6: CPU kinds)")
    ap.add_argument("--refine", default="all", help="the refine mode (default all)")
    ap.add_argument("--json", action="store_true", help="print the whole record as JSON")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.reconstructor import Reconstructor
    from hoitg.core.runtime.machine import cpu_info
    from hoitg.model.training.photos import find_cases

    rec = Reconstructor.open(Bundle.load(a.export), refine=a.refine)
    try:
        cases = [jitter_case(rec, c, a.runs, a.noise) for c in find_cases(a.photos)]
    finally:
        rec.close()
    means = {k: round(float(np.mean([r[k] for c in cases for r in c["runs"] if r[k] is not None])), 4) for k in SCORES}
    lowest = [min(c["runs"][i]["object_mesh_iou"] for c in cases) for i in range(a.runs + 1)]
    record = {"machine": cpu_info(), "noise": a.noise, "runs": a.runs, "refine": a.refine, "cases": cases,
              "mean_over_runs": means, "lowest_object_iou_per_run": [round(v, 4) for v in lowest],
              "jump_rate": round(sum(c["jumps"] for c in cases) / max(1, a.runs * len(cases)), 3)}
    if a.json:
        print(json.dumps(record, indent=1))
        return 0
    m = record["machine"]
    print(f"machine: {m['cpu']} ({', '.join(m['isa']) or 'no AVX2'}), {m['cores']} cores; noise {a.noise:g}, "
          f"{a.runs} nudged runs a case, refine={a.refine}")
    print("| case | object IoU mean (min-max) | human IoU | contact cm | penetration cm | jumps |")
    print("|---|---|---|---|---|---|")
    for c in cases:
        cell = lambda k: (f"{c['scores'][k]['mean']:.3f} ({c['scores'][k]['min']:.3f}-{c['scores'][k]['max']:.3f})"  # noqa: E731
                          if k in c["scores"] else "-")
        print(f"| {c['case']} | " + " | ".join(cell(k) for k in SCORES) + f" | {c['jumps']}/{a.runs} |")
    print(f"mean over cases and runs: {means}; the lowest object IoU of each run: {record['lowest_object_iou_per_run']}; "
          f"jump rate {record['jump_rate']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
