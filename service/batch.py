"""``hoitg batch`` and ``hoitg predict``: offline inference over folders of images.

Three ways to run the same job, with the same preprocessing and the same answers:
``--export DIR`` (in-process onnxruntime, batched), ``--server URL`` (a running
``hoitg serve``, concurrent requests with retries) and ``--ray [ADDRESS]`` (Ray Data,
an actor pool of ORT sessions). Inputs: the reference demo layout (``IN/img``,
``IN/mask_h``, ``IN/mask_o``, ``IN/bbox``, ``IN/obj_name``) or a JSONL/CSV manifest.
Outputs: ``OUT/<name>.json`` and ``OUT/<name>.glb`` (written atomically), and
``OUT/summary.json``. Torch-free.
"""
from __future__ import annotations

import csv
import json
import math
import os
import re
import sys
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from hoitg.core.masks.segment import seg_options

IMAGE_EXTS = (".jpg", ".jpeg", ".png")


def _box_column(record: dict, key: str, problems: list):
    """A manifest's [x, y, w, h] column (a list, or JSON text in a CSV) -> list or None (a problem noted
    where it is anything else)."""
    box = record.get(key)
    if box is None or (isinstance(box, str) and not box.strip()):
        return None
    if isinstance(box, str):
        try:
            box = json.loads(box)
        except json.JSONDecodeError:
            problems.append(f"{key} {box[:60]!r} is not JSON [x, y, w, h]")
            return None
    if not (isinstance(box, list) and len(box) == 4 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in box)):
        problems.append(f"{key} must be [x, y, w, h] (four numbers), got {json.dumps(box)[:60]}")
        return None
    return box


_NAME_OK = re.compile(r"[^A-Za-z0-9._-]")
RESERVED_NAMES = ("summary",)  # OUT/summary.json is the job's own


def safe_names(names: list[str]) -> list[str]:
    """Output names that stay inside OUT: every character but letters, digits, ``._-`` becomes ``_`` (no
    separators, no absolute paths, no ``..``), no leading dot (hidden files, ``.done``), at most 120
    characters; ``summary`` (the job's own file) and repeats get a suffix ``-2``, ``-3`` in row order."""
    out, seen = [], set()
    for k, n in enumerate(names):
        base = _NAME_OK.sub("_", str(n)).lstrip(".")[:120] or f"row{k}"
        if base.lower() in RESERVED_NAMES:
            base += "-1"
        name, i = base, 1
        while name.lower() in seen:
            i += 1
            name = f"{base}-{i}"
        seen.add(name.lower())
        out.append(name)
    return out


def _text_field(record: dict, key: str, problems: list) -> str | None:
    v = record.get(key)
    if v is None or v == "":
        return None
    if not isinstance(v, str):
        problems.append(f"{key} must be a path (a string), got {json.dumps(v)[:60]}")
        return None
    return v


@dataclass
class Row:
    name: str
    image: str
    object: str | None
    human_mask: str | None = None
    object_mask: str | None = None
    bbox: list | None = None
    instances: str | None = None  # a JSON string (the contents of the instances file)
    problems: list = field(default_factory=list)
    object_box: list | None = None  # [x, y, w, h] around the object: GrabCut cuts its mask out
    contact: list | None = None  # the body parts touching the object (hoitg.core.fit.object_search.parse_contact)


# ------------------------------------------------------------------ inputs
def _find(folder: Path, stem: str):
    for ext in IMAGE_EXTS:
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    return None


def rows_from_demo_layout(root: Path, default_object: str | None = None) -> list[Row]:
    rows = []
    img_dir = root / "img"
    for p in sorted(img_dir.iterdir()):
        if p.suffix.lower() not in IMAGE_EXTS:
            continue
        name = p.stem
        row = Row(name, str(p), default_object)
        for attr, sub in (("human_mask", "mask_h"), ("object_mask", "mask_o")):
            m = _find(root / sub, name)
            setattr(row, attr, str(m) if m else None)
        bb = root / "bbox" / f"{name}.json"
        if bb.is_file():
            try:
                row.bbox = json.loads(bb.read_text())["bbox"]
            except (json.JSONDecodeError, KeyError, TypeError):
                row.problems.append(f"{bb} is not {{\"bbox\": [x, y, w, h]}}")
        on = root / "obj_name" / f"{name}.json"
        if on.is_file():
            try:
                v = json.loads(on.read_text())["obj_name"]
                row.object = v[0] if isinstance(v, list) else v
            except (json.JSONDecodeError, KeyError, TypeError, IndexError):
                row.problems.append(f"{on} is not {{\"obj_name\": [\"name\"]}}")
        rows.append(row)
    return rows


def rows_from_manifest(path: Path, default_object: str | None = None) -> list[Row]:
    base = path.parent
    if path.suffix.lower() == ".csv":
        with open(path, newline="") as f:
            records = list(csv.DictReader(f))
    else:
        records = []
        for k, line in enumerate(path.read_text().splitlines(), 1):
            if line.strip():
                try:
                    records.append(json.loads(line))
                except json.JSONDecodeError as e:
                    records.append({"_problem": f"{path}:{k}: not JSON ({e.msg})"})
    rows = []
    for k, r in enumerate(records):
        if not isinstance(r, dict):
            rows.append(Row(f"row{k}", "", None, problems=[
                f"{path.name} row {k + 1} is a JSON {type(r).__name__}, not an object {{\"image\": ..., \"object\": ...}}"]))
            continue
        rel = lambda v: str((base / v) if v and not Path(v).is_absolute() else v) if v else None  # noqa: E731
        problems = []
        image = rel(_text_field(r, "image", problems))
        name = r.get("name")
        if isinstance(name, bool) or (name is not None and not isinstance(name, (str, int))):
            problems.append(f"name must be a string, got {json.dumps(name)[:60]}")
            name = None
        name = str(name) if name not in (None, "") else (Path(image).stem if image else f"row{k}")
        obj = r.get("object")
        if isinstance(obj, int) and not isinstance(obj, bool):
            obj = str(obj)  # a catalog id
        elif obj is not None and not isinstance(obj, str):
            problems.append(f"object must be a catalog name or id, got {json.dumps(obj)[:60]}")
            obj = None
        row = Row(name, image or "", obj or default_object, rel(_text_field(r, "human_mask", problems)),
                  rel(_text_field(r, "object_mask", problems)), problems=problems)
        if "_problem" in r:
            row.problems.append(r["_problem"])
        if not image and not any(p.startswith("image ") for p in problems):
            row.problems.append("no image path")
        row.bbox = _box_column(r, "bbox", row.problems)
        row.object_box = _box_column(r, "object_box", row.problems)
        if r.get("contact") not in (None, ""):
            from hoitg.core.fit.object_search import parse_contact

            try:
                row.contact = parse_contact(r["contact"] if isinstance(r["contact"], (str, list)) else str(r["contact"]))
            except (ValueError, TypeError) as e:
                row.problems.append(f"contact: {e}")
        inst = r.get("instances")
        if inst:
            ip = Path(rel(inst)) if isinstance(inst, str) and not inst.strip().startswith(("[", "{")) else None
            if ip is not None:
                if ip.is_file():
                    row.instances = ip.read_text()
                else:
                    row.problems.append(f"instances file {ip} not found")
            else:
                row.instances = inst if isinstance(inst, str) else json.dumps(inst)
        rows.append(row)
    return rows


def load_rows(inp: Path, default_object: str | None = None, follow_symlinks: bool = False) -> list[Row]:
    """The job's rows; output names made safe (``safe_names``); a file reached through a symbolic link that
    leaves the input folder (the demo folder, or the manifest's) is a problem unless ``follow_symlinks``."""
    inp = Path(inp)
    if inp.is_dir():
        if not (inp / "img").is_dir():
            raise FileNotFoundError(f"{inp} has no img/ folder: use the demo layout (img/, mask_h/, mask_o/, "
                                    "bbox/, obj_name/) or pass a .jsonl/.csv manifest")
        rows = rows_from_demo_layout(inp, default_object)
        home = inp
    elif inp.is_file():
        rows = rows_from_manifest(inp, default_object)
        home = inp.parent
    else:
        raise FileNotFoundError(f"input {inp} not found")
    for r, name in zip(rows, safe_names([r.name for r in rows])):
        r.name = name
    if not follow_symlinks:
        home = home.resolve()
        for r in rows:
            for what in ("image", "human_mask", "object_mask"):
                p = getattr(r, what)
                if not p:
                    continue
                real = Path(p).resolve()
                if real != Path(os.path.abspath(p)) and not real.is_relative_to(home):
                    r.problems.append(f"{what} {p} is a symbolic link out of the input folder (to {real}); pass "
                                      "--follow-symlinks to allow it")
    return rows


def validate_rows(rows: list[Row], catalog_names: list[str]) -> None:
    for r in rows:
        if r.image and not Path(r.image).is_file():
            r.problems.append(f"image {r.image} not found")
        for what in ("human_mask", "object_mask"):
            p = getattr(r, what)
            if p and not Path(p).is_file():
                r.problems.append(f"{what} {p} not found")
        if not r.object:
            r.problems.append("no object name (obj_name/<name>.json, an 'object' column, or --object)")
        elif r.object not in catalog_names and not (r.object.isascii() and r.object.isdecimal()
                                                    and int(r.object) < len(catalog_names)):
            r.problems.append(f"unknown object {r.object!r} (valid: {', '.join(catalog_names)})")


# ------------------------------------------------------------------ outputs
class OutputError(OSError):
    """OUT cannot be written (full, read-only, gone): the job stops (exit 3)."""


def atomic_write(path: Path, data: bytes) -> None:
    # a fresh temporary name, created 0666 less the umask as open() would (mkstemp's 0600 would keep the
    # outputs from whoever reads OUT), then renamed over the target
    tmp = str(path.parent / f".{path.name}.{uuid.uuid4().hex[:12]}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


DONE_DIR = ".done"  # OUT/.done/<name>.json: written last, it marks an image finished


def _glb_complete(path: Path) -> bool:
    """A GLB's 12-byte header says its total length: a file cut short disagrees with it."""
    with open(path, "rb") as f:
        head = f.read(12)
    return len(head) == 12 and head[:4] == b"glTF" and int.from_bytes(head[8:12], "little") == path.stat().st_size


def outputs_valid(out: Path, name: str) -> bool:
    """Finished: the completion record exists and both files have the sizes it records, the JSON
    parses and the GLB is as long as its header says."""
    j, g, rec = out / f"{name}.json", out / f"{name}.glb", out / DONE_DIR / f"{name}.json"
    try:
        r = json.loads(rec.read_text())
        if j.stat().st_size != r["json_bytes"] or g.stat().st_size != r["glb_bytes"]:
            return False
        return "object" in json.loads(j.read_text()) and _glb_complete(g)
    except (OSError, ValueError, KeyError, TypeError):
        return False


def write_outputs(out: Path, name: str, answer: dict, glb: bytes) -> None:
    import hashlib

    js = json.dumps(answer).encode()
    atomic_write(out / f"{name}.glb", glb)
    atomic_write(out / f"{name}.json", js)
    (out / DONE_DIR).mkdir(exist_ok=True)
    record = {"json_bytes": len(js), "glb_bytes": len(glb), "glb_sha256": hashlib.sha256(glb).hexdigest(),
              "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    atomic_write(out / DONE_DIR / f"{name}.json", json.dumps(record).encode())  # last: marks the image done


def _read_row(row: Row):
    read = lambda p: Path(p).read_bytes() if p else None  # noqa: E731
    return read(row.image), read(row.human_mask), read(row.object_mask)


def _unexpected(e: Exception) -> str:
    import logging

    logging.getLogger("hoitg.batch").warning("unexpected error on a row", exc_info=True)
    return f"unexpected error ({type(e).__name__}: {str(e)[:200]}); please report it with this row"


# ------------------------------------------------------------------ runners
class LocalRunner:
    """In-process: the bundle's ORT session, images batched through the service's preprocessing."""

    def __init__(self, export: Path, threads: int = 0, batch_size: int = 4, seg: dict | None = None,
                 refine: str = "all", runtime: str = "ort"):
        from hoitg.core.bundle.bundle import Bundle
        from hoitg.core.reconstructor import Reconstructor

        self.bundle = Bundle.load(export)
        self.reconstructor = Reconstructor.open(self.bundle, threads, runtime=runtime, refine=refine, seg=seg)
        self.runtime = self.reconstructor.runtime
        self.batch_size = batch_size
        self.refine = refine
        self.catalog_names = self.bundle.catalog.names

    def run(self, rows: list[Row], stop=None):
        """Yields (row, answer | None, glb | None, error | None, seconds) for each row; once
        ``stop`` (a threading.Event) is set, no new batch is started. The network runs once per chunk of
        ``batch_size`` rows, between the Reconstructor's two halves."""
        from hoitg.core.common.errors import InputError
        from hoitg.core.request.request import Request

        rec = self.reconstructor
        for k in range(0, len(rows), self.batch_size):
            if stop is not None and stop.is_set():
                return
            chunk = rows[k:k + self.batch_size]
            t0 = time.perf_counter()
            ready = []
            for r in chunk:
                try:
                    img, hm, om = _read_row(r)
                    ready.append((r, rec.prepare(Request(img, r.object, hm, om, r.instances, r.bbox, r.object_box,
                                                         contact=r.contact))))
                except (InputError, OSError, KeyError) as e:
                    yield r, None, None, getattr(e, "message", str(e)), time.perf_counter() - t0
                except Exception as e:  # noqa: BLE001 - one row never ends the job
                    yield r, None, None, _unexpected(e), time.perf_counter() - t0
            if not ready:
                continue
            out = self.runtime.run(np.stack([p.prep.crop for _, p in ready]), np.array([p.object_id for _, p in ready]))
            dt = (time.perf_counter() - t0) / len(ready)
            for b, (r, p) in enumerate(ready):
                t1 = time.perf_counter()
                try:
                    res = rec.finish(p, {k2: v[b] for k2, v in out.items()})
                    glb = res.glb()
                except Exception as e:  # noqa: BLE001
                    yield r, None, None, _unexpected(e), dt + time.perf_counter() - t1
                    continue
                yield r, res.to_answer(), glb, None, dt + time.perf_counter() - t1


class ServerRunner:
    """Against ``hoitg serve``: concurrent requests, retries with backoff on 503 and connection errors."""

    def __init__(self, url: str, concurrency: int = 4, retries: int = 5, timeout: float = 120.0,
                 refine: str | None = None, api_key: str | None = None):
        import httpx

        self.url = url.rstrip("/")
        self.concurrency, self.retries, self.timeout, self.refine = concurrency, retries, timeout, refine
        self.headers = {"X-API-Key": api_key} if api_key else {}
        try:
            r = httpx.get(self.url + "/v1/objects", timeout=10, headers=self.headers)
        except httpx.HTTPError as e:
            raise ConnectionError(f"cannot reach the server at {self.url} ({e}); start it with 'hoitg serve'") from e
        if r.status_code == 401:
            raise ConnectionError(f"the server at {self.url} needs an API key: pass --api-key KEY or set HOITG_API_KEY"
                                  if not api_key else f"the server at {self.url} refused the API key given (401): "
                                  "check --api-key / HOITG_API_KEY")
        try:
            objs = r.json() if r.status_code == 200 else None
            self.catalog_names = [o["name"] for o in objs]
        except (ValueError, TypeError, KeyError) as e:
            raise ConnectionError(f"the server at {self.url} answered /v1/objects with HTTP {r.status_code}, not the "
                                  "catalog: is it 'hoitg serve'?") from e

    def _one(self, client, row: Row):
        import base64

        import httpx

        t0 = time.perf_counter()
        try:
            contents = _read_row(row)
        except OSError as e:
            return row, None, None, f"cannot read the row's files: {e}", time.perf_counter() - t0
        files = {what: (Path(p).name, b) for what, p, b in
                 zip(("image", "human_mask", "object_mask"), (row.image, row.human_mask, row.object_mask), contents)
                 if b is not None}
        data = {"object": row.object}
        if row.bbox:
            data["bbox"] = json.dumps(row.bbox)
        if row.object_box:
            data["object_box"] = json.dumps(row.object_box)
        if self.refine:
            data["refine"] = self.refine
        if row.contact is not None:
            data["contact"] = ",".join(row.contact) or "none"
        if row.instances:
            data["instances"] = row.instances
        delay = 0.5
        for attempt in range(self.retries + 1):
            try:
                r = client.post(self.url + "/v1/reconstruct", params={"include": "glb"}, files=files, data=data,
                                timeout=self.timeout, headers=self.headers)
            except httpx.TransportError as e:
                err = f"connection error: {e}"
            else:
                if r.status_code == 200:
                    a = r.json()
                    glb = base64.b64decode(a.pop("glb_base64"))
                    return row, a, glb, None, time.perf_counter() - t0
                try:
                    body = r.json()
                    detail = body.get("detail", r.text) if isinstance(body, dict) else r.text
                except ValueError:
                    detail = r.text
                err = f"HTTP {r.status_code}: {detail}"
                if r.status_code != 503:
                    return row, None, None, err, time.perf_counter() - t0  # 4xx: retrying will not help
                delay = max(delay, float(r.headers.get("retry-after", delay)))
            if attempt < self.retries:
                time.sleep(delay)
                delay = min(delay * 2, 10)
        return row, None, None, f"{err} (after {self.retries} retries)", time.perf_counter() - t0

    def run(self, rows: list[Row], stop=None, grace_s: float | None = None):
        """Yields answers as they come; once ``stop`` is set, requests not yet sent are cancelled
        and those in flight are waited for (at most ``grace_s``, default the request timeout)."""
        from concurrent.futures import FIRST_COMPLETED, wait

        import httpx

        grace = self.timeout if grace_s is None else grace_s
        with httpx.Client() as client:
            ex = ThreadPoolExecutor(self.concurrency)
            pending = {ex.submit(self._one, client, r) for r in rows}
            stop_at = None
            try:
                while pending:
                    if stop is not None and stop.is_set() and stop_at is None:
                        stop_at = time.monotonic()
                        pending = {f for f in pending if not f.cancel()}  # only those running remain
                    if stop_at is not None and time.monotonic() - stop_at > grace:
                        break
                    done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                    for f in done:
                        if not f.cancelled():
                            yield f.result()
            finally:
                for f in pending:
                    f.cancel()
                ex.shutdown(wait=False, cancel_futures=True)


class _RayPredictor:
    """One ORT session per Ray actor; a batch of rows in, JSON answers and GLBs out."""

    def __init__(self, export: str, threads: int = 1, seg: dict | None = None, refine: str = "all",
                 runtime: str = "ort"):
        self.runner = LocalRunner(Path(export), threads, batch_size=1 << 30, seg=seg, refine=refine, runtime=runtime)

    def __call__(self, batch: dict) -> dict:
        rows = [Row(**json.loads(s)) for s in batch["row"]]
        answers, glbs, errors, secs = [], [], [], []
        for row, answer, glb, err, dt in self.runner.run(rows):
            answers.append(json.dumps(answer) if answer else "")
            glbs.append(glb or b"")
            errors.append(err or "")
            secs.append(dt)
        return {"row": batch["row"], "answer": np.array(answers, dtype=object), "glb": np.array(glbs, dtype=object),
                "error": np.array(errors, dtype=object), "seconds": np.array(secs)}


class RayRunner:
    """Ray Data: ``map_batches`` with an actor pool of ORT sessions (local Ray without an address)."""

    def __init__(self, export: Path, address: str | None = None, actors: int = 2, batch_size: int = 4,
                 threads: int = 1, seg: dict | None = None, refine: str = "all", runtime: str = "ort"):
        try:
            import ray
        except ImportError as e:
            raise RuntimeError("Ray is not installed: pip install -e '.[ray]'") from e
        from hoitg.core.bundle.bundle import Bundle

        self.export = str(Path(export).resolve())
        self.catalog_names = Bundle.load(export).catalog.names
        self.actors, self.batch_size, self.threads, self.seg, self.refine = actors, batch_size, threads, seg, refine
        self.runtime = runtime
        if not ray.is_initialized():
            ray.init(address=address or None, num_cpus=None if address else max(actors, os.cpu_count() or 1),
                     include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)

    def run(self, rows: list[Row], stop=None):
        import ray

        ds = ray.data.from_items([{"row": json.dumps(asdict(r))} for r in rows])
        ds = ds.map_batches(_RayPredictor, fn_constructor_args=(self.export, self.threads, self.seg, self.refine, self.runtime), batch_size=self.batch_size,
                            concurrency=self.actors, num_cpus=1, batch_format="numpy")
        by_name = {r.name: r for r in rows}
        for rec in ds.iter_rows():
            if stop is not None and stop.is_set():
                return
            r = by_name[json.loads(rec["row"])["name"]]
            ans = json.loads(rec["answer"]) if rec["answer"] else None
            yield r, ans, (bytes(rec["glb"]) or None), (rec["error"] or None), float(rec["seconds"])


# ------------------------------------------------------------------ the job
def run_batch(rows: list[Row], runner, out: Path, overwrite: bool = False, strict: bool = False,
              progress: bool = True, summary_every_s: float = 2.0) -> dict:
    """Run the job; ``OUT/summary.json`` is rewritten as it goes (``state`` running, then
    finished or interrupted). The first SIGINT (Ctrl-C) stops new work and lets what is in
    flight finish and be written; a second one aborts at once."""
    import signal
    import threading

    from tqdm import tqdm

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(e.errno, f"cannot create the output folder {out}: {e.strerror}") from e
    validate_rows(rows, runner.catalog_names)
    bad = [r for r in rows if r.problems]
    failures = [{"name": r.name, "reason": "; ".join(r.problems)} for r in bad]
    if strict and bad:
        return {"refused": True, "failures": failures, "total": len(rows)}
    todo, skipped = _to_do(rows, out, overwrite)
    lat, done, interrupted = [], 0, False
    stop = threading.Event()
    t0 = time.perf_counter()

    def summary(state: str) -> dict:
        wall = time.perf_counter() - t0
        pct = lambda q: round(float(np.percentile(np.array(lat) * 1000, q)), 1) if lat else None  # noqa: E731
        s = {"state": state, "total": len(rows), "done": done, "skipped": skipped, "failed": len(failures),
             "not_started": len(todo) - done - (len(failures) - len(bad)), "failures": failures,
             "interrupted": state == "interrupted",
             "latency_ms": {"p50": pct(50), "p95": pct(95), "p99": pct(99)},
             "images_per_s": round(done / wall, 3) if wall > 0 and done else 0.0, "wall_s": round(wall, 2)}
        try:
            atomic_write(out / "summary.json", json.dumps(s, indent=2).encode())
        except OSError as e:
            if state != "failed":
                raise
            s["summary_unwritten"] = str(e)  # OUT itself is what failed: the caller prints the summary
        return s

    previous = _stop_on_sigint(stop)
    bar = tqdm(total=len(todo), desc="batch", unit="img", disable=not progress)
    write_error = None
    last = time.monotonic()
    try:
        summary("running")
        for row, answer, glb, err, dt in runner.run(todo, stop):
            if err:
                failures.append({"name": row.name, "reason": err})
            else:
                write_outputs(out, row.name, answer, glb)
                done += 1
                lat.append(dt)
            bar.update(1)
            if time.monotonic() - last > summary_every_s:
                summary("running")
                last = time.monotonic()
    except KeyboardInterrupt:
        interrupted = True
    except OSError as e:  # OUT is full, read-only or gone: nothing more can be written
        write_error = f"cannot write to {out}: {e.strerror or e}"
        stop.set()
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    bar.close()
    if write_error is not None:
        s = summary("failed")
        s["error"] = write_error
        return s
    return summary("interrupted" if interrupted or stop.is_set() else "finished")


def _to_do(rows: list[Row], out: Path, overwrite: bool) -> tuple[list[Row], int]:
    """The valid rows still to run, and how many are skipped (their outputs are in OUT and whole)."""
    todo, skipped = [], 0
    for r in rows:
        if r.problems:
            continue
        if not overwrite and outputs_valid(out, r.name):
            skipped += 1
        else:
            todo.append(r)
    return todo, skipped


def _stop_on_sigint(stop):
    """On the main thread: the first SIGINT sets ``stop``, a second raises KeyboardInterrupt. -> the handler it
    replaced (None off the main thread, where signals cannot be caught)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def on_sigint(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()
        print("\nstopping: finishing the images in flight (Ctrl-C again to abort)", file=sys.stderr)

    return signal.signal(signal.SIGINT, on_sigint)


def make_runner(args):
    if args.server:
        return ServerRunner(args.server, args.concurrency, args.retries, refine=args.refine, api_key=args.api_key)
    if args.ray is not None:
        return RayRunner(Path(args.export or _default_export()), args.ray or None, args.actors, args.batch_size,
                         seg=seg_options(args), refine=args.refine or "all", runtime=getattr(args, "runtime", "ort"))
    return LocalRunner(Path(args.export or _default_export()), args.threads, args.batch_size, seg_options(args),
                       refine=args.refine or "all", runtime=getattr(args, "runtime", "ort"))


def _default_export():
    from hoitg.service.settings import default_export_dir

    return default_export_dir()


def batch_arguments(p) -> None:
    """``hoitg batch``'s flags (hoitg/cli.py lists the command)."""
    from hoitg.core.fit.refine import MODES as REFINE_MODES
    from hoitg.core.common.cli_args import seg_args
    from hoitg.core.runtime.runtime import RUNTIMES

    p.add_argument("--input", required=True, help="a folder with img/ [mask_h/ mask_o/ bbox/ obj_name/], or a .jsonl/.csv "
                                                  "manifest (columns: image, object, human_mask, object_mask, bbox, instances, name)")
    p.add_argument("--out", required=True, help="output folder: <name>.json, <name>.glb, summary.json (made if missing)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--server", help="URL of a running 'hoitg serve'")
    g.add_argument("--export", help="run this bundle in-process (default: the bundled one)")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run on Ray Data (local Ray without ADDRESS) with --export's bundle")
    p.add_argument("--object", help="object for rows that do not name one")
    p.add_argument("--api-key", default=os.environ.get("HOITG_API_KEY") or None,
                   help="with --server: the server's API key (default: $HOITG_API_KEY), sent as X-API-Key")
    p.add_argument("--concurrency", type=int, default=4, help="parallel requests to the server")
    p.add_argument("--retries", type=int, default=5, help="retries on 503 / connection errors (not on 4xx)")
    p.add_argument("--batch-size", type=int, default=4, help="images per ORT call (in-process and Ray)")
    p.add_argument("--actors", type=int, default=2, help="Ray actors (one ORT session each)")
    p.add_argument("--threads", type=int, default=0, help="ORT threads in-process")
    p.add_argument("--overwrite", action="store_true", help="redo images whose outputs exist")
    p.add_argument("--follow-symlinks", action="store_true",
                   help="read files through symbolic links that leave the input folder (refused by default)")
    p.add_argument("--strict", action="store_true", help="refuse the whole batch if any row is invalid")
    p.add_argument("--refine", choices=list(REFINE_MODES),
                   help="fit the answers to the masks after the network (default all; with --server: the server's)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--runtime", default="auto", choices=list(RUNTIMES),
                   help="with --export or --ray: the inference runtime (auto: the fastest here within 1 mm of "
                        "onnxruntime fp32, as 'hoitg serve')")
    seg_args(p)


def batch_cli(args) -> int:
    """Exit codes: 0 all done, 1 some rows failed, 2 refused (bad input, --strict), 3 OUT could not be
    written (full disk, read-only), 130 interrupted."""
    rows = load_rows(Path(args.input), args.object, follow_symlinks=args.follow_symlinks)
    runner = make_runner(args)
    try:
        summary = run_batch(rows, runner, Path(args.out), args.overwrite, args.strict, progress=not args.quiet)
    except OutputError as e:
        print(f"hoitg batch: error: {e.strerror}", file=sys.stderr)
        return 3
    if summary.get("error"):
        print(f"hoitg batch: error: {summary['error']}; stopped after {summary['done']} written "
              f"({summary['failed']} failed, {summary['not_started']} not started). Free space or fix OUT's "
              "permissions and run it again: finished images are kept", file=sys.stderr)
        if summary.get("summary_unwritten"):
            print(json.dumps({k: summary[k] for k in ("state", "total", "done", "failed", "not_started")}),
                  file=sys.stderr)
        return 3
    if summary.get("refused"):
        print(f"refused: {len(summary['failures'])} of {summary['total']} rows are invalid (--strict):", file=sys.stderr)
        for f in summary["failures"]:
            print(f"  {f['name']}: {f['reason']}", file=sys.stderr)
        return 2
    print(f"{summary['done']} done, {summary['skipped']} skipped (outputs exist; --overwrite to redo), "
          f"{summary['failed']} failed; {summary['images_per_s']} images/s; summary in {Path(args.out) / 'summary.json'}")
    for f in summary["failures"]:
        print(f"  failed {f['name']}: {f['reason']}", file=sys.stderr)
    if summary["interrupted"]:
        print("interrupted: finished images are kept, re-run to continue", file=sys.stderr)
        return 130
    return 1 if summary["failed"] else 0


def predict_arguments(p) -> None:
    """``hoitg predict``'s flags (hoitg/cli.py lists the command)."""
    from hoitg.core.fit.refine import MODES as REFINE_MODES
    from hoitg.core.common.cli_args import seg_args

    p.add_argument("--image", required=True, help="the photo (JPEG or PNG)")
    p.add_argument("--object", required=True, help="catalog name (e.g. chairblack) or id (hoitg objects)")
    p.add_argument("--human-mask", help="the person's mask, photo-sized PNG (without: the person model finds it)")
    p.add_argument("--object-mask", help="the object's mask, photo-sized PNG (without: the segmenter)")
    p.add_argument("--instances", help="a JSON file of Detectron2/COCO-style instances")
    p.add_argument("--bbox", help="[x, y, w, h]")
    p.add_argument("--object-box", help="[x, y, w, h] around the object: its mask is cut out by GrabCut "
                   "when no object mask is given")
    p.add_argument("--refine", choices=list(REFINE_MODES),
                   help="fit the answer to the masks after the network (default all; with --server: the server's)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--server", help="URL of a running 'hoitg serve'")
    g.add_argument("--export", help="run this bundle in-process (default: the bundled one)")
    p.add_argument("--api-key", default=os.environ.get("HOITG_API_KEY") or None,
                   help="with --server: the server's API key (default: $HOITG_API_KEY), sent as X-API-Key")
    p.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: all cores)")
    p.add_argument("--out", required=True, help="folder for <name>.json, <name>.glb and <name>_overlay.png")
    p.add_argument("--json", action="store_true", help="print the whole JSON answer instead of a one-line summary")
    seg_args(p)


def predict_cli(args) -> int:
    import cv2

    from hoitg.core.common.render import overlay

    row = Row(Path(args.image).stem, args.image, args.object, args.human_mask, args.object_mask,
              json.loads(args.bbox) if args.bbox else None,
              Path(args.instances).read_text() if args.instances else None,
              object_box=json.loads(args.object_box) if getattr(args, "object_box", None) else None)
    runner = (ServerRunner(args.server, 1, refine=args.refine, api_key=args.api_key) if args.server else
              LocalRunner(Path(args.export or _default_export()), args.threads, 1, seg_options(args),
                          refine=args.refine or "all"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    validate_rows([row], runner.catalog_names)
    if row.problems:
        print("error: " + "; ".join(row.problems), file=sys.stderr)
        return 2
    for r, answer, glb, err, _ in runner.run([row]):
        if err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        write_outputs(out, r.name, answer, glb)
        import io

        import trimesh

        scene = trimesh.load(io.BytesIO(glb), file_type="glb")
        img = cv2.cvtColor(cv2.imread(r.image), cv2.COLOR_BGR2RGB)
        from hoitg.core.answer.results import GLTF_FROM_OPENCV  # the GLB is in glTF's frame: back to the camera's

        meshes = [(scene.geometry["human"].vertices * GLTF_FROM_OPENCV, scene.geometry["human"].faces, (90, 140, 230)),
                  (scene.geometry["object"].vertices * GLTF_FROM_OPENCV, scene.geometry["object"].faces, (230, 140, 60))]
        ov = overlay(img, meshes, answer["camera"]["focal_px"], answer["camera"]["principal_px"])
        cv2.imwrite(str(out / f"{r.name}_overlay.png"), cv2.cvtColor(ov, cv2.COLOR_RGB2BGR))
        o = answer["object"]
        for w in answer.get("warnings", []):
            print(f"warning: {w}", file=sys.stderr)
        if getattr(args, "json", False):
            print(json.dumps(answer, indent=2))
        else:
            t = ", ".join(f"{v:.3f}" for v in o["translation"])
            ag = answer.get("agreement", {})
            iou = "/".join("-" if ag.get(k) is None else f"{ag[k]:.2f}" for k in ("human_mask_iou", "object_mask_iou"))
            print(f"{r.name}: {o['name']} at T = [{t}] m, human pose from {answer['human'].get('pose_source', 'network')}, "
                  f"mask IoU {iou}, masks {answer['masks']['source']}; wrote {out / r.name}.json, .glb, "
                  "_overlay.png")
    return 0
