#!/usr/bin/env bash
# Rebuild the bundled default model (exports/default) from scratch, as it was made:
#   synthetic data -> HOI training (two runs) -> segmenter training -> evaluation -> export
#   with the metrics, the mean baseline and the segmenter.
# About 4 hours on 2 CPU cores. Run from the repository root with the [train] extra installed.
set -euo pipefail
RUNS=${RUNS:-runs}
# the HOI network's data: the flat renders of the shipped runs (before --appearance existed)
hoitg synth --n 4000 --out "$RUNS/synth_train" --seed 0 --workers 2 --appearance off
hoitg synth --n 200 --out "$RUNS/synth_test" --seed 12345 --workers 2 --appearance off
# the segmenter's: appearance-randomised scenes (docs/DATA.md)
hoitg synth --n 4000 --out "$RUNS/synth_app_train" --seed 101 --workers 2
hoitg synth --n 200 --out "$RUNS/synth_app_val" --seed 202 --workers 2
# run 1: from scratch (813 steps in its 78 minutes)
hoitg train --config lite --body anny --data "$RUNS/synth_train" --out "$RUNS/lite_anny" \
    --epochs 2 --batch-size 8 --lr 2e-4 --max-minutes 78 --ckpt-every 50 --val-every 150 --workers 0
# run 2: the weights of run 1, a new optimizer and schedule (lr 2e-4, x0.1 at step 855)
hoitg train --config lite --body anny --data "$RUNS/synth_train" --out "$RUNS/lite_anny2" \
    --init "$RUNS/lite_anny/last.pt" --epochs 3 --batch-size 8 --lr 2e-4 --max-minutes 115 \
    --ckpt-every 50 --val-every 150 --workers 0
# run 2 continued to step 1,100 at lr 2e-5 (runs/lite_anny2b, the --resume of run 2; a session's last minutes)
hoitg train --config lite --body anny --data "$RUNS/synth_train" --out "$RUNS/lite_anny2b" \
    --resume "$RUNS/lite_anny2/last.pt" --epochs 3 --batch-size 8 --lr 2e-4 --max-steps 1100 \
    --ckpt-every 25 --val-every 150 --workers 0
# run 3: the residual refinement (lite's refine_residual). The shipped runs 1-2 trained the
# reference's absolute-output encoder (lite before refine_residual), and run 3's --init restarted
# its last linear at zero; rebuilt today, runs 1-2 are residual already (nothing to restart), so
# the result is close to, not bit-equal with, the shipped weights.
hoitg train --config lite --body anny --data "$RUNS/synth_train" --out "$RUNS/lite_res" \
    --init "$RUNS/lite_anny2b/last.pt" --epochs 3 --batch-size 8 --lr 2e-4 --ckpt-every 25 --val-every 150 --workers 0
# the segmenter (32 minutes; the person mask as its fourth input channel)
hoitg train-segmenter --data "$RUNS/synth_app_train" --val-data "$RUNS/synth_app_val" --out "$RUNS/seg_app" --minutes 32
# ... fine-tuned on appearance and flat scenes pooled (14 minutes)
hoitg synth --n 2000 --out "$RUNS/synth_plain_train" --seed 303 --workers 2 --appearance off
hoitg train-segmenter --data "$RUNS/synth_app_train" "$RUNS/synth_plain_train" --val-data "$RUNS/synth_app_val" \
    --init "$RUNS/seg_app/segmenter.pt" --lr 1e-3 --out "$RUNS/seg" --minutes 14
CKPT="$RUNS/lite_res/last.pt"
hoitg export --config lite --body anny --checkpoint "$CKPT" --precision fp32 --out "$RUNS/cand_fp32" \
    --baseline-data "$RUNS/synth_train" --segmenter "$RUNS/seg/segmenter.pt"
for m in gt predicted none; do
    hoitg evaluate --export "$RUNS/cand_fp32" --data "$RUNS/synth_test" --masks $m --json > "$RUNS/eval_model_$m.json"
done
hoitg evaluate --export "$RUNS/cand_fp32" --data "$RUNS/synth_test" --baseline mean --json > "$RUNS/eval_baseline.json"
python scripts/default_metrics.py "$RUNS" > "$RUNS/metrics.json"
hoitg export --config lite --body anny --checkpoint "$CKPT" --precision fp16w --out exports/default \
    --baseline-data "$RUNS/synth_train" --metrics "$RUNS/metrics.json" --segmenter "$RUNS/seg/segmenter.pt"
# the person model: MediaPipe's BlazePose from the mediapipe 0.10.14 wheel, converted to ONNX
[ -x .venv-mediapipe/bin/python ] || (python3 -m venv .venv-mediapipe && .venv-mediapipe/bin/pip install mediapipe==0.10.14)
python -m hoitg.model.export.build_person --export exports/default --mediapipe-python .venv-mediapipe/bin/python
