"""The held-out metrics recorded in the default bundle's manifest (scripts/make_default.sh):
``python scripts/default_metrics.py RUNS [HELD_OUT]`` reads RUNS/eval_model_{gt,predicted,none}.json
and RUNS/eval_baseline.json and prints one JSON object (HELD_OUT: the data folder they were
measured on, default RUNS/synth_test)."""
import json
import sys
from pathlib import Path

runs = Path(sys.argv[1])
keys = ("cd_human_cm", "cd_object_cm", "contact_precision", "contact_recall", "object_rotation_error_deg",
        "object_translation_error_cm", "n")
held = sys.argv[2] if len(sys.argv) > 2 else f"{runs}/synth_test"
out = {"held_out": f"{held} (seed 12345)"}
for m in ("gt", "predicted", "none"):
    d = json.loads((runs / f"eval_model_{m}.json").read_text())
    out[f"model_masks_{m}"] = {k: d.get(k) for k in keys + ("mask_iou_human", "mask_iou_object", "segmenter_ms",
                                                             "hoi_network_ms") if d.get(k) is not None}
b = json.loads((runs / "eval_baseline.json").read_text())
out["mean_baseline"] = {k: b.get(k) for k in keys if b.get(k) is not None}
print(json.dumps(out, indent=2))
