#!/usr/bin/env bash
# Rebuild the bundled default model (exports/default) from scratch, as it was made:
#   synthetic data -> training -> evaluation -> export with metrics and the mean baseline.
# About 2 hours on 2 CPU cores. Run from the repository root with the [train] extra installed.
set -euo pipefail
RUNS=${RUNS:-runs}
hoitg synth --n 4000 --out "$RUNS/synth_train" --seed 0 --workers 2
hoitg synth --n 200 --out "$RUNS/synth_test" --seed 12345 --workers 2
hoitg train --config lite --body anny --data "$RUNS/synth_train" --out "$RUNS/lite_anny" \
    --epochs 2 --batch-size 8 --lr 2e-4 --max-minutes 78 --ckpt-every 50 --val-every 150 --workers 0
CKPT="$RUNS/lite_anny/last.pt"
hoitg export --config lite --body anny --checkpoint "$CKPT" --precision fp32 --out "$RUNS/cand_fp32" \
    --baseline-data "$RUNS/synth_train"
hoitg evaluate --export "$RUNS/cand_fp32" --data "$RUNS/synth_test" --json > "$RUNS/eval_model.json"
hoitg evaluate --export "$RUNS/cand_fp32" --data "$RUNS/synth_test" --baseline mean --json > "$RUNS/eval_baseline.json"
python - "$RUNS" <<'PY'
import json, sys
runs = sys.argv[1]
m, b = (json.load(open(f"{runs}/eval_{k}.json")) for k in ("model", "baseline"))
keys = ("cd_human_cm", "cd_object_cm", "contact_precision", "contact_recall", "n")
json.dump({"held_out": f"{runs}/synth_test (seed 12345)", "model": {k: m[k] for k in keys},
           "mean_baseline": {k: b[k] for k in keys}}, open(f"{runs}/metrics.json", "w"), indent=2)
PY
hoitg export --config lite --body anny --checkpoint "$CKPT" --precision fp16w --out exports/default \
    --baseline-data "$RUNS/synth_train" --metrics "$RUNS/metrics.json"
