#!/usr/bin/env bash
# images/s of `hoitg batch` in each mode on the same folder (16 images, 1280x960, with masks).
# Usage: bash scripts/bench_batch.sh [BUNDLE] [SYNTH_FOLDER]
set -euo pipefail
BUNDLE=${1:-exports/default}
SRC=${2:-runs/synth_test}
W=$(mktemp -d)
python - "$SRC" "$W/in" <<'PY'
import json, sys, cv2
from pathlib import Path
src, dst = Path(sys.argv[1]) / "samples", Path(sys.argv[2])
for sub in ("img", "mask_h", "mask_o", "obj_name"):
    (dst / sub).mkdir(parents=True)
meta = json.load(open(src.parent / "meta.json"))
import numpy as np
for i in range(16):
    b = src / f"{i:06d}"
    cv2.imwrite(str(dst / "img" / f"{i:03d}.jpg"), cv2.resize(cv2.imread(f"{b}.jpg"), (1280, 960)))
    for m, sub in (("human", "mask_h"), ("object", "mask_o")):
        cv2.imwrite(str(dst / sub / f"{i:03d}.png"), cv2.resize(cv2.imread(f"{b}_{m}.png", 0), (1280, 960), interpolation=cv2.INTER_NEAREST))
    oid = int(np.load(f"{b}.npz")["object_id"])
    (dst / "obj_name" / f"{i:03d}.json").write_text(json.dumps({"obj_name": [meta["catalog"][oid]]}))
PY
rate() { python -c "import json,sys; print(json.load(open(sys.argv[1]))['images_per_s'])" "$1/summary.json"; }
hoitg batch --input "$W/in" --out "$W/local" --export "$BUNDLE" --batch-size 4 --quiet >/dev/null || true
echo "in-process (batch 4): $(rate $W/local) images/s"
PORT=8799
hoitg serve --export "$BUNDLE" --port $PORT >/dev/null 2>&1 &
SERVER=$!
until curl -sf localhost:$PORT/readyz >/dev/null; do sleep 0.5; done
for c in 1 4; do
    hoitg batch --input "$W/in" --out "$W/server$c" --server http://127.0.0.1:$PORT --concurrency $c --quiet >/dev/null || true
    echo "server, $c concurrent: $(rate $W/server$c) images/s"
done
kill $SERVER
hoitg batch --input "$W/in" --out "$W/ray" --export "$BUNDLE" --ray --actors 2 --batch-size 4 --quiet >/dev/null 2>&1 || true
echo "ray, 2 actors: $(rate $W/ray) images/s"
rm -rf "$W"
