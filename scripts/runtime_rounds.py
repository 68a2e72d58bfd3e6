"""Time the bundle's runtimes in alternating rounds of fresh processes: the steadier comparison.

On a shared 2-core machine one process's timings drift by up to 1.5x from minute to minute, and
engines timed one after another in one process disturb each other (their idle thread pools), so
``hoitg bench --export`` alone can rank them wrongly. This runs each runtime in a process of its own,
round after round (ort, then each other runtime, again), times ``--runs`` calls at batch 1 on the
bundle's first probe crop after a warm-up, and prints each round's medians, the medians over rounds,
and each runtime's speed-up over onnxruntime paired within a round.

    python scripts/runtime_rounds.py --export exports/default --rounds 5
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys


def one(export: str, runtime: str, runs: int, threads: int) -> float:
    code = f"""
import time, numpy as np
from hoitg.core.bundle.bundle import Bundle
from hoitg.core.runtime.runtime import make_engine, network_feeds, probe_feeds
b = Bundle.load({export!r})
f = network_feeds(b, *probe_feeds(b)[0])
e = make_engine({runtime!r}, b, {threads})
for _ in range(5):
    e.run(f)
ts = []
for _ in range({runs}):
    t = time.perf_counter(); e.run(f); ts.append(time.perf_counter() - t)
print(float(np.median(ts)) * 1000)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"{runtime}: {r.stderr.strip().splitlines()[-1]}")
    return float(r.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--export", default="exports/default", help="the bundle")
    ap.add_argument("--runtimes", default="openvino,openvino-mixed,openvino-bf16",
                    help="comma-separated runtimes to compare with ort (hoitg.core.runtime.runtime.RUNTIMES)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--runs", type=int, default=25, help="timed calls per process (median kept)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    from hoitg.core.runtime.machine import cpu_info

    names = ["ort"] + [n for n in a.runtimes.split(",") if n and n != "ort"]
    rounds = []
    for k in range(a.rounds):
        row = {n: round(one(a.export, n, a.runs, a.threads), 1) for n in names}
        rounds.append(row)
        print(f"round {k + 1}: " + "  ".join(f"{n} {v} ms" for n, v in row.items()), file=sys.stderr, flush=True)
    cpu = cpu_info()
    summary = {"cpu": cpu.get("cpu"), "isa": cpu.get("isa"), "threads": a.threads, "rounds": rounds,
               "median_ms": {n: statistics.median(r[n] for r in rounds) for n in names},
               "speedup_vs_ort_paired": {n: round(statistics.median(r["ort"] / r[n] for r in rounds), 2) for n in names}}
    if a.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{summary['cpu']} ({', '.join(summary['isa'] or [])}), {a.threads} threads, {a.rounds} rounds of "
              f"{a.runs} calls")
        print("| runtime | median ms | speed-up vs ort (paired, median) |\n|---|---|---|")
        for n in names:
            print(f"| {n} | {summary['median_ms'][n]:.1f} | {summary['speedup_vs_ort_paired'][n]} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
