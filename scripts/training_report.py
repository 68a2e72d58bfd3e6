"""Print the training curve and the held-out metrics of a run as Markdown (for docs/TRAINING.md).

    python scripts/training_report.py runs/lite_anny runs/eval_model.json runs/eval_baseline.json [runs/eval_nomask.json]
"""
import csv
import json
import statistics
import sys
from pathlib import Path

run = Path(sys.argv[1])
rows = list(csv.DictReader(open(run / "log.csv")))
cols = ["vertices_full", "joints_3d", "joints_2d", "init_pose", "object_vertices", "init_object_translation", "total"]
print("| steps | " + " | ".join(cols) + " | val MPVPE mm | val object keypoints mm |")
print("|---" * (len(cols) + 3) + "|")
step = 50
for a in range(0, len(rows), step):
    sel = rows[a:a + step]
    vals = [r for r in sel if r.get("val_mpvpe_mm")]
    v = f"{float(vals[-1]['val_mpvpe_mm']):.0f}" if vals else ""
    o = f"{float(vals[-1]['val_object_kp_mm']):.0f}" if vals else ""
    print(f"| {sel[0]['step']}-{sel[-1]['step']} | " + " | ".join(f"{statistics.mean(float(r[c]) for r in sel):.3f}" for c in cols)
          + f" | {v} | {o} |")
print()
names = ["model (GT masks)", "mean baseline", "model (no masks)"]
print("| | CD human cm | CD object cm | contact precision | contact recall | images |")
print("|---|---|---|---|---|---|")
for name, path in zip(names, sys.argv[2:]):
    e = json.load(open(path))
    f = lambda k: "n/a" if e.get(k) is None else f"{e[k]:.3f}"  # noqa: E731
    print(f"| {name} | {e['cd_human_cm']:.2f} | {e['cd_object_cm']:.2f} | {f('contact_precision')} | "
          f"{f('contact_recall')} | {e['n']} |")
