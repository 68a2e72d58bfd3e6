"""Time the refine stage of two versions of the code, interleaved, on a folder of real-photo cases.

    python scripts/ab_refine.py --photos ../shared/realphotos --a REV_OR_DIR --b REV_OR_DIR [--rounds 2]

Each side is a git revision (checked out into a temporary worktree) or a folder holding a checkout; each round
runs A then B in fresh processes, and each process prepares every case once, runs the network once, and times
``Reconstructor.finish`` (the answer and the fits) ``--repeats`` times. This machine's speed drifts by 20-40%
from one minute to the next, so only the two sides of one round compare.

Why a script: putting a worktree on PYTHONPATH does not run its code. The editable install's import finder
maps ``hoitg`` to this checkout before ``sys.path`` is searched; the child process here leaves that finder out
and imports the side's own ``hoitg/`` (its core is all the refine stage needs).
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r'''
import json, sys, time
sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f)]
sys.path.insert(0, sys.argv[1])
from pathlib import Path
import numpy as np
import hoitg
assert Path(hoitg.__file__).resolve().is_relative_to(Path(sys.argv[1]).resolve()), hoitg.__file__
try:
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.request.request import Request
except ImportError:  # the layout before session 13
    from hoitg.core.bundle import Bundle
    from hoitg.core.reconstructor import Request
from hoitg.core.reconstructor import Reconstructor
rec = Reconstructor.open(Bundle.load(Path(sys.argv[2])), threads=2)
items = []
for case in sorted(d for d in Path(sys.argv[3]).iterdir() if (d / "case.json").is_file()):
    spec = json.loads((case / "case.json").read_text())
    p = rec.prepare(Request(image=(case / "photo.jpg").read_bytes(), object=spec["object"],
                            human_mask=(case / "human_mask.png").read_bytes(),
                            object_mask=(case / "object_mask.png").read_bytes()))
    out = rec.runtime.run(p.prep.crop[None], np.array([p.object_id]))
    items.append((case.name, p, {k: v[0] for k, v in out.items()}))
times = {name: [] for name, _, _ in items}
for _ in range(int(sys.argv[4])):
    for name, p, o in items:
        t = time.process_time()
        res = rec.finish(p, o)
        ms = res.timings_ms["refine"] if hasattr(res, "timings_ms") else res.answer["timings_ms"]["refine"]
        times[name].append(1000 * (time.process_time() - t) if sys.argv[5] == "cpu" else ms)
print(json.dumps(times))
'''


def side(spec: str, keep: list) -> Path:
    """A revision -> its worktree (made here, removed at the end); a folder -> itself."""
    p = Path(spec)
    if p.is_dir():
        return p.resolve()
    wt = Path(tempfile.mkdtemp(prefix="hoitg-ab-")) / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(wt), spec], check=True)
    keep.append(wt)
    return wt


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Prints each round's per-case medians and the median over the cases (ms).")
    ap.add_argument("--photos", type=Path, required=True, help="a folder of cases (photo.jpg, the two masks, case.json)")
    ap.add_argument("--a", required=True, help="a git revision or a checkout folder (the baseline)")
    ap.add_argument("--b", default=str(ROOT), help="a git revision or a checkout folder (default: this checkout)")
    ap.add_argument("--export", type=Path, default=ROOT / "exports" / "default", help="the bundle both sides serve")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds (A then B each)")
    ap.add_argument("--repeats", type=int, default=3, help="timed finish() calls per case and process")
    ap.add_argument("--cpu", action="store_true",
                    help="the process's CPU time of each finish() instead of the refine stage's wall time: steadier "
                         "where the machine's speed drifts (a shared VM); counts every thread's time")
    args = ap.parse_args(argv)
    made: list = []
    try:
        sides = {"A": side(args.a, made), "B": side(args.b, made)}
        for r in range(args.rounds):
            for name, root in sides.items():
                out = subprocess.run([sys.executable, "-c", CHILD, str(root), str(args.export.resolve()),
                                      str(args.photos.resolve()), str(args.repeats),
                                      "cpu" if args.cpu else "wall"],
                                     capture_output=True, text=True, check=True)
                times = json.loads(out.stdout.strip().splitlines()[-1])
                per_case = {k: statistics.median(v) for k, v in times.items()}
                print(f"round {r + 1} {name} ({root}): median {statistics.median(per_case.values()):.1f} ms"
                      f"{' CPU' if args.cpu else ''}; "
                      + ", ".join(f"{k} {v:.0f}" for k, v in per_case.items()), flush=True)
    finally:
        for wt in made:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(wt)], check=False)
            shutil.rmtree(wt.parent, ignore_errors=True)


if __name__ == "__main__":
    main()
