"""Print the training curve of a run and held-out metrics as Markdown (for docs/TRAINING.md).

    python scripts/training_report.py RUN [--every 100] [NAME=EVAL.json ...]

e.g. ``python scripts/training_report.py runs/lite_anny2 "model, GT masks=runs/eval_model_gt.json"
"mean baseline=runs/eval_baseline.json"``.
"""
import argparse
import csv
import json
import statistics
from pathlib import Path

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("run")
ap.add_argument("evals", nargs="*", help="NAME=path of a 'hoitg evaluate --json' output")
ap.add_argument("--every", type=int, default=50, help="steps per row of the curve")
args = ap.parse_intermixed_args()
rows = list(csv.DictReader(open(Path(args.run) / "log.csv")))
cols = ["vertices_full", "joints_3d", "joints_2d", "init_pose", "object_vertices", "init_object_translation", "total"]
val_cols = [("val_mpvpe_mm", "val MPVPE mm"), ("val_object_kp_mm", "val object keypoints mm"),
            ("val_pa_mpvpe_mm", "val PA-MPVPE mm"), ("val_init_pa_mpvpe_mm", "val init-stage PA-MPVPE mm")]
val_cols = [(k, name) for k, name in val_cols if k in rows[0]]  # older logs lack the PA columns
print("| steps | lr | " + " | ".join(cols + [name for _, name in val_cols]) + " |")
print("|---" * (len(cols) + len(val_cols) + 2) + "|")
for a in range(0, len(rows), args.every):
    sel = rows[a:a + args.every]
    vals = [r for r in sel if r.get("val_mpvpe_mm")]
    v = [f"{float(vals[-1][k]):.0f}" if vals and vals[-1].get(k) else "" for k, _ in val_cols]
    print(f"| {sel[0]['step']}-{sel[-1]['step']} | {float(sel[-1]['lr']):.0e} | "
          + " | ".join([f"{statistics.mean(float(r[c]) for r in sel):.3f}" for c in cols] + v) + " |")
if args.evals:
    print()
    print("| | CD human cm | CD object cm | contact precision | contact recall | object R error deg | "
          "object T error cm | images |")
    print("|---|---|---|---|---|---|---|---|")
    for item in args.evals:
        name, path = item.rsplit("=", 1)
        e = json.load(open(path))
        f = lambda k, d=3: "n/a" if e.get(k) is None else f"{e[k]:.{d}f}"  # noqa: E731
        print(f"| {name} | {f('cd_human_cm', 2)} | {f('cd_object_cm', 2)} | {f('contact_precision')} | "
              f"{f('contact_recall')} | {f('object_rotation_error_deg', 1)} | {f('object_translation_error_cm', 1)} | "
              f"{e['n']} |")
