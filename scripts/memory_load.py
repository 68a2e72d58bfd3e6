"""The server's memory under sustained load: RSS before, peak during and after N requests
from C concurrent clients (1080p JPEG with PNG masks, and photo-only requests that run the
person model), sampled every 20 ms. Prints a table (and JSON with --json).

    python scripts/memory_load.py --export exports/default --requests 300 --clients 8
"""
from __future__ import annotations

import argparse
import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

from hoitg.core.runtime.machine import cpu_info
from hoitg.core.bundle.probe import masked_photo, person_photo
from hoitg.service.bench import spawn_server


def rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--export", default="exports/default", help="bundle folder (default: %(default)s)")
    ap.add_argument("--requests", type=int, default=300, help="requests in all (default: %(default)s)")
    ap.add_argument("--clients", type=int, default=8, help="concurrent clients (default: %(default)s)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    a = ap.parse_args()
    proc, url = spawn_server(Path(a.export), {"queue_size": 64, "runtime": "ort"}, quiet_stderr=True)
    jpg, hm, om = masked_photo()
    person = person_photo()
    samples, stop = [], threading.Event()

    def sample():
        while not stop.is_set():
            samples.append(rss_mb(proc.pid))
            time.sleep(0.02)

    try:
        before = rss_mb(proc.pid)
        t = threading.Thread(target=sample, daemon=True)
        t.start()
        client = httpx.Client(timeout=120)

        def one(i):
            if person is not None and i % 3 == 2:
                files = {"image": ("p.jpg", person, "image/jpeg")}
            else:
                files = {"image": ("p.jpg", jpg, "image/jpeg"), "human_mask": ("h.png", hm, "image/png"),
                         "object_mask": ("o.png", om, "image/png")}
            return client.post(url + "/v1/reconstruct", files=files, data={"object": "stool"},
                               params={"include": "glb"}).status_code

        t0 = time.time()
        with ThreadPoolExecutor(a.clients) as ex:
            codes = list(ex.map(one, range(a.requests)))
        wall = time.time() - t0
        time.sleep(3)
        stop.set()
        t.join()
        after = rss_mb(proc.pid)
        res = {"cpu": cpu_info(), "requests": a.requests, "clients": a.clients, "ok": codes.count(200),
               "busy_503": codes.count(503), "wall_s": round(wall, 1), "rss_before_mb": round(before, 1),
               "rss_peak_mb": round(max(samples), 1), "rss_after_mb": round(after, 1)}
    finally:
        proc.terminate()
        proc.wait(10)
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"CPU: {res['cpu']}")
        for k, v in res.items():
            if k != "cpu":
                print(f"{k:>14}  {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
