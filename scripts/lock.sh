#!/usr/bin/env bash
# Rebuild requirements/*.lock from the newest releases pyproject.toml allows: fresh venvs,
# install, freeze. Run it on Python 3.11 / Linux x86-64 (the versions CI and the image use),
# then run `bash scripts/test.sh` (which installs from the new locks) before committing them.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m venv "$tmp/service"
"$tmp/service/bin/pip" install -q .
{ echo "# pip install -r requirements/service.lock && pip install --no-deps ."
  echo "# The serving install's exact versions (Python 3.11, Linux x86-64). Rebuild: scripts/lock.sh"
  "$tmp/service/bin/pip" freeze --exclude hoitg; } > requirements/service.lock
python3 -m venv "$tmp/test"
"$tmp/test/bin/pip" install -q torch==2.13.0
"$tmp/test/bin/pip" install -q ".[dev]"
{ echo "# pip install -r requirements/test.lock && pip install --no-deps -e ."
  echo "# The test install's exact versions (Python 3.11, Linux x86-64; torch is PyPI's CPU build). Rebuild: scripts/lock.sh"
  "$tmp/test/bin/pip" freeze --exclude hoitg | sed 's/^torch==\([0-9.]*\)+cpu$/torch==\1/'; } > requirements/test.lock
echo "wrote requirements/service.lock ($(grep -vc '^#' requirements/service.lock) packages) and requirements/test.lock ($(grep -vc '^#' requirements/test.lock))"
