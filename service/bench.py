"""``hoitg bench-service``: the service's overhead and throughput, against the bare ORT call.

Starts ``hoitg serve`` on a bundle (loopback only), then measures
1. the bare onnxruntime call on one preprocessed crop (batch 1), in this process;
2. end-to-end latency of POST /v1/reconstruct with one client (a photo-sized JPEG with masks);
3. end-to-end latency of a request with only the photo (the person model and the segmenter make
   the masks), what the segment stage adds to the rest of that request, and the person model's
   own time on a 1080p photo of a person;
3b. the refinement (``refine=all``) stage's time (the other requests send ``refine=none``), with
   masks only and, on the photo-only requests, with the person model's landmarks (pose stage);
4. throughput with 1, 4 and 16 concurrent clients (bounded request counts), and with 4 clients
   sending ``refine=all`` (the default: refinements side by side).
"""
from __future__ import annotations

import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import httpx
import numpy as np

from hoitg.core.bundle.probe import masked_photo, person_photo


STAGES = ("decode", "preprocess", "queue_wait", "inference", "refine", "postprocess")


def _pct(xs, q):
    return float(np.percentile(np.asarray(xs) * 1000, q))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn_server(export: Path, env: dict | None = None, threads: int = 0, timeout_s: float = 60.0, quiet_stderr=False):
    """Start ``hoitg serve`` on a free loopback port; -> (process, url) once /readyz answers 200.
    ``env``: settings as HOITG_* variables (``{"max_batch": 4}`` -> HOITG_MAX_BATCH=4). A server
    that exits early raises RuntimeError with its stderr."""
    port = free_port()
    e = dict(os.environ, **{f"HOITG_{k.upper()}": str(v) for k, v in (env or {}).items()})
    cmd = [sys.executable, "-m", "hoitg.cli", "serve", "--export", str(export), "--port", str(port)]
    if threads:
        cmd += ["--threads", str(threads)]
    # the server's log goes to a file, not a pipe: a pipe nobody reads fills up and stalls the server
    log = None if quiet_stderr else tempfile.NamedTemporaryFile(prefix="hoitg-serve-", suffix=".log", delete=False)
    proc = subprocess.Popen(cmd, env=e, stdout=subprocess.DEVNULL, stderr=log or subprocess.DEVNULL)
    proc.log_path = log.name if log else None
    url = f"http://127.0.0.1:{port}"
    t_end = time.time() + timeout_s
    while time.time() < t_end:
        try:
            if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise RuntimeError(Path(proc.log_path).read_text() if proc.log_path else
                               f"server exited with {proc.returncode}")
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("server did not become ready")


def bench_service(export: Path, runs: int = 20, clients=(1, 4, 16), threads: int = 0, max_batch: int = 4,
                  max_wait_ms: float = 5.0) -> dict:
    from hoitg.core.bundle.bundle import Bundle

    jpg, hm, om = masked_photo()
    bundle = Bundle.load(export)
    bare = _bare_call_s(bundle, jpg, hm, om, runs, threads)
    person_jpg = person_photo()
    pm_entry = bundle.manifest.get("person_model")
    person_ms = _person_model_ms(bundle, person_jpg, runs, threads) if pm_entry and person_jpg is not None else None

    # onnxruntime, as the bare call it is compared with
    proc, url = spawn_server(export, {"max_batch": max_batch, "max_wait_ms": max_wait_ms, "queue_size": 64,
                                      "runtime": "ort"}, threads,
                             quiet_stderr=True)
    try:
        files = {"image": ("p.jpg", jpg, "image/jpeg"), "human_mask": ("h.png", hm, "image/png"),
                 "object_mask": ("o.png", om, "image/png")}

        def one(client, f=files, refine="none", glb=False):
            t = time.perf_counter()
            # glb: the GLB's own operation (its end-to-end time only: the GLB carries no stage timings)
            r = client.post(url + "/v1/reconstruct" + ("/glb" if glb else ""), files=f,
                            data={"object": "chairblack", "refine": refine}, timeout=120)
            r.raise_for_status()
            if glb:
                return time.perf_counter() - t, None, None
            return time.perf_counter() - t, r.json()["timings_ms"], r.json()["masks"]

        with httpx.Client() as c:
            one(c)
            e2e = [one(c) for _ in range(runs)]  # refine=none: the service's own overhead
            refined = [one(c, files, "all") for _ in range(runs)]
            thorough = [one(c, files, "thorough") for _ in range(max(3, runs // 4))]
            # only the photo: the masks come from the person model and the segmenter (a photo with a
            # person in it; the noise photo without scikit-image, where a bundle without a person model)
            photo = person_jpg if person_jpg is not None else jpg
            image_only = {"image": ("p.jpg", photo, "image/jpeg")}
            seg = None
            if person_jpg is not None or not pm_entry:  # noise has no person: a person model refuses it
                one(c, image_only, "all")
                seg = [one(c, image_only, "all") for _ in range(runs)]
            glb_1080 = [one(c, files, glb=True)[0] for _ in range(runs)]
            big = _phone_photos(lambda *a, **k: one(c, *a, **k), runs)
        lat = [x[0] for x in e2e]
        stages = {k: statistics.median(x[1][k] for x in e2e) for k in STAGES}
        refine_ms = {"p50": round(_pct([x[1]["refine"] / 1000 for x in refined], 50), 1),
                     "p95": round(_pct([x[1]["refine"] / 1000 for x in refined], 95), 1),
                     "end_to_end_p50": round(_pct([x[0] for x in refined], 50), 1),
                     "thorough_p50": round(_pct([x[1]["refine"] / 1000 for x in thorough], 50), 1),
                     "thorough_p95": round(_pct([x[1]["refine"] / 1000 for x in thorough], 95), 1)}
        tput = _throughput(one, clients)
        # the default refinement under load: requests refining side by side on the cores the network needs
        tput_all = _throughput(one, [min(max(clients), 4)], refine="all")
    finally:
        proc.terminate()
        proc.wait(10)
    if seg is None:
        segmenter = {"skipped": "no photo with a person (install scikit-image) for a bundle with a person model"}
    else:
        segmenter = _image_only_summary(seg, person_jpg, person_ms)
    res = _summary(export, runs, bare, lat, stages, segmenter, tput, max_batch, max_wait_ms, threads, refine_ms)
    res["glb_e2e_p50_ms"] = round(_pct(glb_1080, 50), 1)
    res["throughput_refine_all"] = tput_all
    for key, ((w, h), js, glbs, base, glb_base) in big.items():
        p50 = _pct([x[0] for x in js], 50)
        what = "JPEG with restart markers" if key.endswith("_restart") else "JPEG"
        res[key] = {"image": f"{w}x{h} {what} + 2 PNG masks", "e2e_p50_ms": round(p50, 1),
                    "glb_e2e_p50_ms": round(_pct(glbs, 50), 1),
                    "overhead_ratio": round(p50 / _pct(bare, 50), 3), "vs_1080p": round(p50 / _pct(base, 50), 3),
                    "glb_vs_1080p": round(_pct(glbs, 50) / _pct(glb_base, 50), 3),
                    "1080p_alongside_p50_ms": round(_pct(base, 50), 1),
                    "1080p_glb_alongside_p50_ms": round(_pct(glb_base, 50), 1),
                    "work_scale": js[0][2].get("work_scale"),
                    "stage_median_ms": {k: round(statistics.median(x[1][k] for x in js), 1) for k in STAGES}}
    return res


def _phone_photos(one, runs: int) -> dict:
    """Phone photos (12 and 48 megapixels) with their masks, as JSON and as the GLB; each request alternates with a
    1080p one, which its ratio is taken against (this machine's speed drifts between minutes). ``one(files=...,
    glb=...)``: one timed request (the 1080p photo without files)."""
    big = {}
    for key, (w, h), n, rst in (("photo_12mp", (4000, 3000), max(5, runs // 2), 0),
                                ("photo_48mp", (8000, 6000), max(5, runs // 4), 0),
                                # the same with a restart marker every MCU row, as phone cameras write them: the
                                # JPEG decodes in two bands at once (hoitg.core.decode.jpeg_bands)
                                ("photo_12mp_restart", (4000, 3000), max(5, runs // 4), 1),
                                ("photo_48mp_restart", (8000, 6000), max(5, runs // 4), 1)):
        jb, hb, ob = masked_photo(w, h, restart_rows=rst)
        fb = {"image": ("p.jpg", jb, "image/jpeg"), "human_mask": ("h.png", hb, "image/png"),
              "object_mask": ("o.png", ob, "image/png")}
        one(fb)
        pairs = [(one(), one(fb)) for _ in range(n)]
        glb_pairs = [(one(glb=True)[0], one(fb, glb=True)[0]) for _ in range(n)]
        big[key] = ((w, h), [b for _, b in pairs], [b for _, b in glb_pairs], [a[0] for a, _ in pairs],
                    [a for a, _ in glb_pairs])
    return big


def _bare_call_s(bundle, jpg: bytes, hm: bytes, om: bytes, runs: int, threads: int) -> list:
    """The bare network call on the photo's crop (batch 1, onnxruntime, in this process): ``runs`` times, s."""
    from hoitg.core.crop.crop import prepare
    from hoitg.core.decode.image import binarise_mask, decode_image
    from hoitg.core.runtime.runtime import Runtime

    rt = Runtime(bundle, threads)
    img = decode_image(jpg)
    prep = prepare(img, binarise_mask(decode_image(hm, grayscale=True), img.shape, "h"),
                   binarise_mask(decode_image(om, grayscale=True), img.shape, "o"), pre=bundle.preprocessing)
    crop = prep.crop[None]
    rt.run(crop, np.array([7]))
    bare = []
    for _ in range(runs):
        t = time.perf_counter()
        rt.run(crop, np.array([7]))
        bare.append(time.perf_counter() - t)
    return bare


def _person_model_ms(bundle, person_jpg: bytes, runs: int, threads: int) -> dict:
    """The bundle's person model (detector and landmarks) on the person photo: p50 and p95, ms."""
    from hoitg.core.decode.image import decode_image
    from hoitg.core.masks.person import PersonModel

    files = bundle.manifest["person_model"]["files"]
    pm = PersonModel(bundle.root / files["detector"], bundle.root / files["landmarks"], threads)
    pimg = decode_image(person_jpg)
    pm.run(pimg)
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        pm.run(pimg)
        times.append(time.perf_counter() - t)
    return {"p50": round(_pct(times, 50), 1), "p95": round(_pct(times, 95), 1)}


def _throughput(one, clients, refine: str = "none") -> list:
    """For each number of concurrent clients: images/s, latency p50/p95 and the mean network batch (requests
    with ``refine``)."""
    tput = []
    for n in clients:
        total = max(n * 3, 12)
        t = time.perf_counter()
        with ThreadPoolExecutor(n) as ex:
            def job(_):
                with httpx.Client() as c:
                    return one(c, refine=refine)
            res = list(ex.map(job, range(total)))
        dt = time.perf_counter() - t
        tput.append({"clients": n, "requests": total, "images_per_s": round(total / dt, 2),
                     "p50_ms": round(_pct([r[0] for r in res], 50), 1), "p95_ms": round(_pct([r[0] for r in res], 95), 1),
                     "mean_ort_batch": round(float(np.mean([r[1]["ort_batch"] for r in res])), 2)})
    return tput


def _image_only_summary(seg, person_jpg, person_ms) -> dict:
    seg_lat = _pct([x[0] for x in seg], 50)
    seg_stage = statistics.median(x[1]["segment"] for x in seg)
    return {"photo": "1920x1080 JPEG of a person (scikit-image's astronaut)" if person_jpg is not None
                 else "1920x1080 noise JPEG", "mask_source": seg[0][2]["source"], "end_to_end_ms_p50": round(seg_lat, 1),
                 "segment_stage_ms_median": round(seg_stage, 1),
                 "segmenter_adds_percent": round(100 * seg_stage / max(1e-9, seg_lat - seg_stage), 1),
                 # refine=all with the person model's landmarks: the human, pose and object stages
                 "refine_all_with_landmarks_ms_p50": round(statistics.median(x[1]["refine"] for x in seg), 1),
                 "person_model_ms": person_ms}


def _summary(export, runs, bare, lat, stages, segmenter, tput, max_batch, max_wait_ms, threads, refine_ms) -> dict:
    from hoitg.core.runtime.machine import cpu_info

    p50_bare, p50_e2e = _pct(bare, 50), _pct(lat, 50)
    return {"bundle": str(export), "cpu": cpu_info(), "image": "1920x1080 JPEG + 2 PNG masks", "runs": runs,
            "bare_ort_ms": {"p50": round(p50_bare, 1), "p95": round(_pct(bare, 95), 1)},
            "end_to_end_ms": {"p50": round(p50_e2e, 1), "p95": round(_pct(lat, 95), 1)},
            "overhead_p50_percent": round(100 * (p50_e2e - p50_bare) / p50_bare, 1),
            # the names the overhead issue reads
            "e2e_p50_ms": round(p50_e2e, 1), "bare_p50_ms": round(p50_bare, 1),
            "overhead_ratio": round(p50_e2e / p50_bare, 3),
            "stage_median_ms": {k: round(v, 1) for k, v in stages.items()},
            "refine_all_ms": refine_ms, "image_only": segmenter, "throughput": tput,
            "settings": {"max_batch": max_batch, "max_wait_ms": max_wait_ms, "threads": threads}}


def bench_service_arguments(p) -> None:
    """``hoitg bench-service``'s flags (hoitg/cli.py lists the command)."""
    p.add_argument("--export", default=None, help="bundle folder (default: the bundled exports/default)")
    p.add_argument("--runs", type=int, default=20, help="timed requests per row (after a warm-up)")
    p.add_argument("--clients", default="1,4,16", help="concurrent clients to measure throughput with")
    p.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: all cores)")
    p.add_argument("--max-batch", type=int, default=4, help="the micro-batcher's largest batch (throughput rows)")
    p.add_argument("--max-wait-ms", type=float, default=5.0, help="the micro-batcher's wait for a batch to fill, ms")
    p.add_argument("--json", action="store_true", help="print the whole result as JSON (default: a table)")
    p.add_argument("--decode-check", metavar="SCENES", default=None,
                   help="instead of timing: on a folder of synthetic scenes (hoitg synth), each upscaled to "
                        "--megapixels, how far the reduced JPEG decoding moves the answers, against the floor "
                        "that re-encoding the same photo as JPEG quality 95 makes")
    p.add_argument("--scenes", type=int, default=20, help="with --decode-check: how many scenes")
    p.add_argument("--megapixels", type=float, default=12.0, help="with --decode-check: the upscaled photos' size")


def print_table(res: dict) -> None:
    """The headline numbers: end to end against the bare runtime call, and where the time goes (the large photos'
    "vs 1080p": against 1080p requests sent alternately with them)."""
    cpu = res.get("cpu", {})
    print(f"bundle {res['bundle']} on {cpu.get('cpu')} ({cpu.get('cores')} cores; {', '.join(cpu.get('isa', []))})")
    rows = [("1080p JPEG + 2 PNG masks", dict(res, vs_1080p=1.0, glb_vs_1080p=1.0))]
    for key, name in (("photo_12mp", "12 MP JPEG + 2 PNG masks"), ("photo_48mp", "48 MP JPEG + 2 PNG masks"),
                      ("photo_12mp_restart", "12 MP, restart markers"), ("photo_48mp_restart", "48 MP, restart markers")):
        if key in res:
            rows.append((name, dict(res[key], bare_p50_ms=res["bare_p50_ms"])))
    stages = list(res["stage_median_ms"])
    print(f"{'photo':<26}{'e2e p50':>9}{'vs 1080p':>9}{'GLB p50':>9}{'vs 1080p':>9}{'bare p50':>10}{'ratio':>7}  "
          + "".join(f"{s:>12}" for s in stages))
    for name, r in rows:
        print(f"{name:<26}{r['e2e_p50_ms']:>9.1f}{r['vs_1080p']:>9.2f}{r.get('glb_e2e_p50_ms', float('nan')):>9.1f}"
              f"{r['glb_vs_1080p']:>9.2f}{r['bare_p50_ms']:>10.1f}{r['overhead_ratio']:>7.2f}  "
              + "".join(f"{r['stage_median_ms'].get(s, float('nan')):>12.1f}" for s in stages))
    rf = res.get("refine_all_ms") or {}
    if rf:
        print(f"refine stage (1080p, masks given): all p50 {rf['p50']:.0f} ms / p95 {rf['p95']:.0f} ms; "
              f"thorough p50 {rf.get('thorough_p50', float('nan')):.0f} ms / p95 {rf.get('thorough_p95', float('nan')):.0f} ms")
    for tp in res.get("throughput", []):
        print(f"{tp['clients']:>3} clients: {tp['images_per_s']:.2f} images/s, p50 {tp['p50_ms']:.0f} ms, "
              f"mean batch {tp['mean_ort_batch']}")
    for tp in res.get("throughput_refine_all", []):
        print(f"{tp['clients']:>3} clients, refine all: {tp['images_per_s']:.2f} images/s, p50 {tp['p50_ms']:.0f} ms, "
              f"p95 {tp['p95_ms']:.0f} ms")


def answer_moves(a, b) -> dict:
    """How far answer ``b`` is from ``a`` (two hoitg.core.answer.results.Result): the meshes' mean and largest vertex
    displacement (mm), the object's translation (mm) and rotation (degrees)."""
    dh = np.linalg.norm(a.human_vertices - b.human_vertices, axis=1) * 1000
    do = np.linalg.norm(a.object_vertices - b.object_vertices, axis=1) * 1000
    from hoitg.core.fit.object_search import _angle

    ra, rb = np.asarray(a.rotation), np.asarray(b.rotation)
    dt = np.linalg.norm(np.subtract(a.translation, b.translation)) * 1000
    return {"human_mean_mm": float(dh.mean()), "human_max_mm": float(dh.max()), "object_mean_mm": float(do.mean()),
            "object_t_mm": float(dt), "object_r_deg": float(np.degrees(_angle(ra, rb)))}


def decode_check(export: Path, scenes: Path, n: int = 20, megapixels: float = 12.0, refine: str = "none",
                 threads: int = 0) -> dict:
    """Reduced JPEG decoding against the noise floor. Each scene (a render with its masks) is upscaled to
    ``megapixels`` (bicubic; masks nearest) and sent as a JPEG of quality 95 with its PNG masks. Such a photo
    is worked at 1/2-1/8 of its size (hoitg.core.decode.work_scale): the answer with the photo decoded in full
    and averaged down is the reference; the floor is the answer to the same photo decoded and re-encoded at
    quality 95 once more; the reduced answer decodes the first JPEG at 1/k in the DCT domain, as the service
    does. ``native``: the answer to the scene's own photo at its own size (how far the size of a photo moves
    an answer)."""
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.reconstructor import Reconstructor
    from hoitg.core.request.request import Request
    from hoitg.core.runtime.runtime import Runtime
    from hoitg.core.masks.segment import build_chain

    bundle = Bundle.load(export)
    runtime = Runtime(bundle, threads, runtime="ort")
    chain = build_chain(bundle, threads=threads)
    full = Reconstructor(bundle, runtime, chain, refine, max_megapixels=megapixels * 1.1, reduced_decode=False)
    reduced = Reconstructor(bundle, runtime, chain, refine, max_megapixels=megapixels * 1.1, reduced_decode=True)

    def answer(rc, req):
        p = rc.prepare(req)
        out = rc.runtime.run(p.prep.crop[None], np.array([p.object_id]))
        return rc.finish(p, {k: v[0] for k, v in out.items()}), f"1/{p.info['work_scale']}"

    enc = lambda a, ext, *o: cv2.imencode(ext, a, list(o))[1].tobytes()  # noqa: E731
    rows = []
    for k in range(n):
        stem = scenes / "samples" / f"{k:06d}"
        img = cv2.imread(str(stem) + ".jpg")
        h, w = img.shape[:2]
        s = (megapixels * 1e6 / (w * h)) ** 0.5
        size = (int(round(w * s)), int(round(h * s)))
        big = cv2.resize(img, size, interpolation=cv2.INTER_CUBIC)
        photo = enc(big, ".jpg", cv2.IMWRITE_JPEG_QUALITY, 95)
        again = enc(cv2.imdecode(np.frombuffer(photo, np.uint8), cv2.IMREAD_COLOR), ".jpg", cv2.IMWRITE_JPEG_QUALITY, 95)
        masks = [enc(cv2.resize(cv2.imread(f"{stem}_{m}.png", cv2.IMREAD_GRAYSCALE), size,
                                interpolation=cv2.INTER_NEAREST), ".png") for m in ("human", "object")]
        oid = str(int(np.load(str(stem) + ".npz")["object_id"]))
        req = lambda data: Request(data, oid, human_mask=masks[0], object_mask=masks[1])  # noqa: E731
        ref, _ = answer(full, req(photo))
        floor, _ = answer(full, req(again))
        red, at = answer(reduced, req(photo))
        native, _ = answer(full, Request((Path(str(stem) + ".jpg")).read_bytes(), oid,
                                         human_mask=Path(f"{stem}_human.png").read_bytes(),
                                         object_mask=Path(f"{stem}_object.png").read_bytes()))
        row = {"scene": k, "size": list(size), "decoded_at": at, "floor": answer_moves(ref, floor),
               "reduced": answer_moves(ref, red), "native": answer_moves(ref, native)}
        rounded = _rounding_request(photo, masks, int(at.split("/")[1]), oid, seed=k)
        if rounded is not None:
            again_at = answer(full, rounded)
            if again_at[1] == "1/1":  # (a reduced photo that would be reduced again is not the same request)
                row["rounding"] = answer_moves(ref, again_at[0])
        rows.append(row)
    keys = list(rows[0]["floor"])
    summary = {which: {key: {"mean": round(float(np.mean([r[which][key] for r in rows if which in r])), 3),
                             "max": round(float(np.max([r[which][key] for r in rows if which in r])), 3)}
                       for key in keys}
               for which in ("floor", "reduced", "native", "rounding") if any(which in r for r in rows)}
    from hoitg.core.runtime.machine import cpu_info

    return {"scenes": str(scenes), "n": n, "megapixels": megapixels, "refine": refine, "cpu": cpu_info(),
            "decoded_at": {a: sum(r["decoded_at"] == a for r in rows) for a in sorted({r["decoded_at"] for r in rows})},
            "summary": summary, "rows": rows}


def _rounding_request(photo: bytes, masks: list, k: int, oid: str, seed: int):
    """The request worked at 1/``k`` as it is inside the service, but with the reduced photo's 8-bit rounding
    drawn again: the photo decoded in full, its k x k block means (float) plus a uniform +-0.5, rounded; sent at
    the reduced size with the masks reduced as the service reduces them (None for k = 1)."""
    from hoitg.core.bundle.bundle import PAPER_PREPROCESSING as pre
    from hoitg.core.decode.work_scale import sample_mask
    from hoitg.core.request.request import Request

    if k == 1:
        return None
    img = cv2.imdecode(np.frombuffer(photo, np.uint8), cv2.IMREAD_COLOR).astype(np.float64)
    h, w = img.shape[:2]
    img = np.pad(img, ((0, -h % k), (0, -w % k), (0, 0)), mode="edge")
    mean = img.reshape(img.shape[0] // k, k, img.shape[1] // k, k, 3).mean((1, 3))
    noisy = np.clip(np.round(mean + np.random.default_rng(seed).uniform(-0.5, 0.5, mean.shape)), 0, 255)
    small = [sample_mask(cv2.imdecode(np.frombuffer(m, np.uint8), cv2.IMREAD_GRAYSCALE) >= pre.mask_threshold, k)
             for m in masks]
    png = lambda a: cv2.imencode(".png", a)[1].tobytes()  # noqa: E731
    return Request(png(noisy.astype(np.uint8)), oid, human_mask=png(small[0].astype(np.uint8) * 255),
                   object_mask=png(small[1].astype(np.uint8) * 255))


def bench_service_cli(args) -> int:
    from hoitg.service.settings import default_export_dir

    if args.decode_check:
        res = decode_check(Path(args.export or default_export_dir()), Path(args.decode_check), args.scenes,
                           args.megapixels, threads=args.threads)
        if args.json:
            print(json.dumps(res, indent=2))
        else:
            print(f"{res['n']} scenes at {res['megapixels']:g} MP, worked at {res['decoded_at']}; "
                  "mean / max over the scenes, against the photo decoded in full (CPU: "
                  f"{res['cpu'].get('cpu', '?')}):")
            cols = [("floor", "re-encoded q95"), ("reduced", "reduced"), ("rounding", "8-bit rounding"),
                    ("native", "its own size")]
            for key in res["summary"]["floor"]:
                print(f"  {key:<16}" + "".join(f"   {name} {res['summary'][w][key]['mean']:7.3f} / "
                                                f"{res['summary'][w][key]['max']:7.3f}"
                                                for w, name in cols if w in res["summary"]))
        return 0

    res = bench_service(Path(args.export or default_export_dir()), args.runs, tuple(int(c) for c in args.clients.split(",")), args.threads,
                        args.max_batch, args.max_wait_ms)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print_table(res)
    return 0
