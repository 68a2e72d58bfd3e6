#!/usr/bin/env bash
# Install everything the tests need on a fresh machine, then run them.
# By default the exact versions of requirements/test.lock (what CI runs); with --latest as
# the first argument, the newest releases pyproject.toml allows instead, in .venv-latest, so
# that a breaking release shows up before users meet it (a separate job, not the README's).
# torch is the CPU build pinned in pyproject ([train]); installing it first keeps pip
# from resolving a CUDA build. Debian's chromium is for the web page's browser test.
set -euo pipefail
cd "$(dirname "$0")/.."
latest=0
if [ "${1:-}" = "--latest" ]; then
    latest=1
    shift
fi
if ! command -v chromium >/dev/null 2>&1; then
    (apt-get update -qq && apt-get install -y -qq chromium) >/dev/null 2>&1 \
        || echo "warning: could not install chromium; the browser test will fail under CI" >&2
fi
# promtool (Prometheus' linter, for /metrics) out of Debian's prometheus package, unpacked, not installed: the
# package would also install and start a Prometheus server
if ! command -v promtool >/dev/null 2>&1 && [ ! -x .tools/bin/promtool ]; then
    (set -e; d=$(mktemp -d); cd "$d"
     apt-get download prometheus >/dev/null 2>&1 || { apt-get update -qq && apt-get download prometheus; }
     dpkg-deb -x prometheus_*.deb x; cd - >/dev/null; mkdir -p .tools/bin; cp "$d/x/usr/bin/promtool" .tools/bin/
     rm -rf "$d") >/dev/null 2>&1 || echo "warning: promtool could not be unpacked; the /metrics lint will fail under CI" >&2
fi
# mediapipe (the person model's reference answers) in a venv of its own: it drags jax and a
# second OpenCV that would clash with the project's opencv-python-headless
if [ ! -x .venv-mediapipe/bin/python ] || ! .venv-mediapipe/bin/python -c "import mediapipe, skimage" 2>/dev/null; then
    (python3 -m venv .venv-mediapipe && .venv-mediapipe/bin/pip install -q "mediapipe==0.10.14" scikit-image) \
        >/dev/null 2>&1 || echo "warning: mediapipe 0.10.14 could not be installed; its comparison test will skip" >&2
fi
# Khronos' glTF validator (npm) checks the GLBs the service writes
if command -v npm >/dev/null 2>&1 && [ ! -d .npm-tools/node_modules/gltf-validator ]; then
    (mkdir -p .npm-tools && cd .npm-tools && npm install --silent --no-audit --no-fund gltf-validator@2.0.0-dev.3.10) \
        >/dev/null 2>&1 || echo "warning: gltf-validator could not be installed; the GLB validation will skip" >&2
fi
venv=.venv
[ "$latest" = 1 ] && venv=.venv-latest
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
. "$venv/bin/activate"
python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
pip install -q torch==2.13.0
if [ "$latest" = 1 ]; then
    pip install -q --upgrade --upgrade-strategy eager -e ".[dev]"
else
    pip install -q -r requirements/test.lock
    pip install -q --no-deps -e .
fi
exec python -m pytest -q -p no:cacheprovider "$@"
