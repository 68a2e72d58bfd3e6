"""Hostile and odd inputs against a real `hoitg serve` process: each is a 4xx JSON answer
naming what was wrong, quickly, and the server stays alive, ready and lean after all of them.
Also the limits (chunked and Content-Length uploads through urllib, PNG bombs), overload,
start-up and shutdown, and the security basics."""
import io
import json
import signal
import struct
import subprocess
import sys
import time
import urllib.error
import urllib.request
import zlib
from concurrent.futures import ThreadPoolExecutor

import cv2
import httpx
import numpy as np
import pytest

from hoitg.core.masks.instances import rle_encode
from test_service import blur_photo, png, post, start_server

W, H = 640, 480
BIG = 4611686018427387904


def rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


@pytest.fixture(scope="module")
def hostile(lite_bundle):
    proc, url = start_server(lite_bundle[0], max_batch=2, max_wait_ms=5, queue_size=8, max_upload_mb=2,
                             request_timeout_s=20)
    yield proc, url
    proc.terminate()
    proc.wait(10)


@pytest.fixture(scope="module")
def scene():
    return blur_photo(W, H, 3, (100, 420, 250, 380), (250, 430, 340, 520))


def inst(label, seg, **kw):
    return {"label": label, "segmentation": seg, **kw}


def hostile_cases(scene):
    jpg, hm, om = scene
    rle_h = rle_encode(hm > 0)
    poly = [[340.0, 250.0, 519.0, 250.0, 519.0, 429.0, 340.0, 429.0]]
    deep = "[" * 5000 + "]" * 5000
    cases = {
        "rle counts that wrap int64": {"instances": json.dumps([inst("person", {"size": [1, 1], "counts": [BIG] * 4 + [1]})])},
        "rle counts beyond int64": {"instances": json.dumps([inst("person", {"size": [H, W], "counts": [10 ** 30, 1]})])},
        "rle negative counts": {"instances": json.dumps([inst("person", {"size": [H, W], "counts": [-5, H * W + 5]})])},
        "rle string that does not decode": {"instances": json.dumps([inst("person", {"size": [H, W], "counts": "~~~~"})])},
        "rle string cut inside a number": {"instances": json.dumps([inst("person", {"size": [H, W], "counts": "1Z"})])},
        "rle of a huge size": {"instances": json.dumps([inst("person", {"size": [40000, 50000], "counts": [2 * 10 ** 9]})])},
        "rle size of bools": {"instances": json.dumps([inst("person", {"size": [True, True], "counts": [1]})])},
        "score as text": {"instances": json.dumps([inst("person", rle_h, score="high")])},
        "category_id as text": {"instances": json.dumps([{"category_id": "x", "segmentation": rle_h}])},
        "bbox as a number": {"instances": json.dumps([inst("person", rle_h, bbox=5)])},
        "bbox with infinity": {"instances": json.dumps([inst("person", rle_h, bbox=[0, 0, 1e999, 1])])},
        "instances nested 5000 deep": {"instances": deep},
        "segmentation nested 5000 deep": {"instances": '[{"label": "person", "segmentation": ' + deep + "}]"},
        "bbox nested 5000 deep": {"bbox": deep},
        "object_box nested 5000 deep": {"object_box": deep},
        "keypoints nested 5000 deep": {"keypoints": deep},
        "bbox of 1e308": {"bbox": "[0, 0, 1e308, 1e308]"},
        "bbox NaN": {"bbox": "[NaN, 0, 10, 10]"},
        "bbox as text": {"bbox": '["a", "b", "c", "d"]'},
        "object_box 1e308": {"object_box": "[0, 0, 1e308, 1e308]"},
        "polygon with NaN": {"instances": json.dumps([inst("stool", [[float("nan"), 1, 2, 3, 4, 5]])])},
        "polygon with Infinity": {"instances": '[{"label": "stool", "segmentation": [[Infinity, 1, 2, 3, 4, 5]]}]'},
        "polygon at 1e300": {"instances": json.dumps([inst("stool", [[1e300, 1, 2, 3, 1e300, 5]])])},
        "polygon of text": {"instances": json.dumps([inst("stool", [["a", "b", "c", "d", "e", "f"]])])},
        "polygon of two points": {"instances": json.dumps([inst("stool", [[1, 2, 3, 4]])])},
        "too many instances": {"instances": json.dumps([inst("stool", poly)] * 300)},
        "keypoints of bools": {"keypoints": json.dumps([[True, True, True]] * 17)},
        "keypoints NaN": {"keypoints": json.dumps([[1, 2, 0.5]] * 16 + [[float("nan"), 2, 0.5]])},
        "refine unknown": {"refine": "everything"},
    }
    return cases


def test_every_hostile_field_is_a_4xx_json_naming_it(hostile, scene):
    proc, url = hostile
    jpg, hm, om = scene
    files = {"image": ("p.jpg", jpg, "image/jpeg")}
    mfiles = {**files, "human_mask": ("h.png", png(hm), "image/png"), "object_mask": ("o.png", png(om), "image/png")}
    # warm: the first answers allocate the session's buffers
    assert post(url, mfiles, {"object": "stool"}).status_code == 200
    rss0 = rss_mb(proc.pid)
    for name, fields in hostile_cases(scene).items():
        t = time.perf_counter()
        r = post(url, files, {"object": "stool", **fields})
        dt = time.perf_counter() - t
        assert r.status_code == 422, (name, r.status_code, r.text[:300])
        assert r.headers["content-type"] == "application/json" and r.json()["detail"], name
        assert dt < 5, (name, dt)  # nothing hangs (polygons with NaN took 13-30 s of CPU)
        assert httpx.get(url + "/readyz").status_code == 200, name
    for obj, code in (("\u00b2", 404), ("\u0667", 404), ("9" * 5000, 404), ("x" * 100000, 404), (" stool ", 200)):
        r = post(url, mfiles, {"object": obj})
        assert r.status_code == code and r.headers["content-type"] == "application/json", (obj[:10], r.text[:200])
    assert rss_mb(proc.pid) - rss0 < 300, "memory grew by more than 300 MB over the hostile suite"


def test_cases_that_must_work(hostile, scene):
    """COCO allows instances without bbox; a red or blue mask is foreground; masks of a photo's
    stored size follow its EXIF orientation."""
    _, url = hostile
    jpg, hm, om = scene
    files = {"image": ("p.jpg", jpg, "image/jpeg")}
    no_bbox = [inst("person", rle_encode(hm > 0)), inst("stool", [[340, 250, 519, 250, 519, 429, 340, 429]])]
    r = post(url, files, {"object": "stool", "instances": json.dumps(no_bbox)})
    assert r.status_code == 200 and r.json()["masks"]["source"] == "instances", r.text[:300]
    ref = post(url, {**files, "human_mask": ("h.png", png(hm), "image/png"),
                     "object_mask": ("o.png", png(om), "image/png")}, {"object": "stool", "refine": "none"}).json()
    red = np.zeros((H, W, 3), np.uint8)
    red[..., 2] = hm  # BGR: pure red
    blue = np.zeros((H, W, 3), np.uint8)
    blue[..., 0] = om
    r = post(url, {**files, "human_mask": ("h.png", png(red), "image/png"),
                   "object_mask": ("o.png", png(blue), "image/png")}, {"object": "stool", "refine": "none"})
    assert r.status_code == 200, r.text[:300]
    assert np.allclose(r.json()["object"]["translation"], ref["object"]["translation"], atol=1e-6)
    # a photo stored landscape with EXIF orientation 6 (turn 90 degrees clockwise to view)
    from PIL import Image

    upright = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)  # H x W
    stored = np.ascontiguousarray(np.rot90(upright, 1))  # W x H: what a phone writes
    exif = Image.Exif()
    exif[0x0112] = 6
    buf = io.BytesIO()
    Image.fromarray(stored[..., ::-1]).save(buf, "JPEG", exif=exif.tobytes(), quality=95)
    raw_h, raw_o = np.ascontiguousarray(np.rot90(hm, 1)), np.ascontiguousarray(np.rot90(om, 1))
    r = post(url, {"image": ("e.jpg", buf.getvalue(), "image/jpeg"), "human_mask": ("h.png", png(raw_h), "image/png"),
                   "object_mask": ("o.png", png(raw_o), "image/png")}, {"object": "stool", "refine": "none"})
    assert r.status_code == 200, r.text[:300]
    a = r.json()
    assert a["camera"]["image_size"] == [W, H]  # upright
    assert np.allclose(a["crop_box_px"], ref["crop_box_px"], atol=1.0)  # the masks were turned with the photo


def png_bomb(w, h) -> bytes:
    """A valid PNG header for w x h with a tiny (deflated zeros) start of data."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 1000)) + chunk(b"IEND", b"")


def test_limits_reach_ordinary_clients(hostile, scene):
    _, url = hostile
    jpg, hm, om = scene
    for w, h in ((30000, 30000), (9000, 6000)):  # past PIL's bomb limit, and just past ours (50 MP)
        r = post(url, {"image": ("b.png", png_bomb(w, h), "image/png")}, {"object": "stool"})
        assert r.status_code == 413 and "megapixels" in r.json()["detail"] or "too many pixels" in r.json()["detail"], r.text
    r = post(url, {"image": ("p.jpg", jpg, "image/jpeg"), "human_mask": ("h.png", png_bomb(30000, 30000), "image/png")},
             {"object": "stool"})
    assert r.status_code == 413, r.text
    # 5 MB against a 2 MB limit, through urllib: with Content-Length, and chunked (no length)
    boundary = "hoitgboundary"
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"object\"\r\n\r\nstool\r\n--{boundary}\r\n"
            f"Content-Disposition: form-data; name=\"image\"; filename=\"p.jpg\"\r\nContent-Type: image/jpeg\r\n\r\n"
            ).encode() + jpg + b"\0" * (5 * 2**20) + f"\r\n--{boundary}--\r\n".encode()
    headers = {"Content-Type": f"multipart/form-data; boundary={boundary}"}
    for chunked in (False, True):
        data = (body[i:i + 65536] for i in range(0, len(body), 65536)) if chunked else body
        req = urllib.request.Request(url + "/v1/reconstruct", data=data, headers=headers, method="POST")
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(req, timeout=30)
        assert e.value.code == 413, chunked
        assert "larger than the limit" in json.loads(e.value.read())["detail"]
    assert httpx.get(url + "/readyz").status_code == 200


def test_overload_answers_503_at_once(lite_bundle, scene):
    jpg, hm, om = scene
    proc, url = start_server(lite_bundle[0], max_batch=1, max_wait_ms=0, queue_size=1)
    try:
        files = {"image": ("p.jpg", jpg, "image/jpeg"), "human_mask": ("h.png", png(hm), "image/png"),
                 "object_mask": ("o.png", png(om), "image/png")}

        client = httpx.Client(timeout=60)

        def one(_):
            r = client.post(url + "/v1/reconstruct", files=files, data={"object": "stool"})
            server_ms = float(r.headers["server-timing"].split("dur=")[1])
            return r.status_code, server_ms / 1000, r

        with ThreadPoolExecutor(10) as ex:
            answers = list(ex.map(one, range(10)))
        client.close()
        busy = [dt for code, dt, _ in answers if code == 503]
        ok = [dt for code, dt, _ in answers if code == 200]
        assert busy and ok
        # refused at once, not after waiting for a place in the queue (the server's own time, from Server-Timing):
        # a small fraction of a served answer's. No absolute bound: with both cores busy serving the accepted
        # requests the event loop answers the refusals 30-70 ms late (a clean CI run measured 53 ms, over the
        # 50 ms this test once allowed), while a served answer takes over a second here
        assert float(np.median(busy)) < 0.25 * min(ok), (busy, ok)
        r = next(r for code, _, r in answers if code == 503)
        assert r.headers["retry-after"] and "busy" in r.json()["detail"]
    finally:
        proc.terminate()
        proc.wait(10)


def wait_in_flight(url: str, n: int, timeout_s: float = 30.0) -> None:
    """Until the server counts ``n`` requests in flight besides the /metrics request asking
    (``hoitg_requests_in_flight``)."""
    t_end = time.time() + timeout_s
    while time.time() < t_end:
        for line in httpx.get(url + "/metrics", timeout=5).text.splitlines():
            if line.startswith("hoitg_requests_in_flight ") and float(line.split()[1]) >= n + 1:
                return
        time.sleep(0.01)
    raise AssertionError(f"fewer than {n} requests in flight after {timeout_s} s")


def test_listens_at_once_ready_after_warm_up_and_drains_on_sigterm(lite_bundle, scene):
    import os

    from hoitg.service.bench import free_port

    jpg, hm, om = scene
    port = free_port()
    env = dict(os.environ, HOITG_WARMUP_RUNS="25")
    proc = subprocess.Popen([sys.executable, "-m", "hoitg.cli", "serve", "--export", str(lite_bundle[0]), "--port",
                             str(port), "--threads", "2"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        seen = []
        t_end = time.time() + 90
        while time.time() < t_end:
            try:
                r = httpx.get(url + "/readyz", timeout=2)
            except httpx.HTTPError:
                time.sleep(0.02)
                continue
            seen.append(r.status_code)
            if r.status_code == 200:
                break
            assert r.status_code == 503 and r.headers["retry-after"] and "not ready" in r.json()["detail"]
            assert httpx.get(url + "/healthz").status_code == 200  # alive while warming up
            time.sleep(0.05)
        assert seen[0] == 503 and seen[-1] == 200, seen
        files = {"image": ("p.jpg", jpg, "image/jpeg"), "human_mask": ("h.png", png(hm), "image/png"),
                 "object_mask": ("o.png", png(om), "image/png")}
        with ThreadPoolExecutor(3) as ex:
            futs = [ex.submit(post, url, files, {"object": "stool"}) for _ in range(3)]
            wait_in_flight(url, 3)  # the requests are in flight (a fixed wait lost one on a loaded machine)
            proc.send_signal(signal.SIGTERM)
            codes = [f.result().status_code for f in futs]
        assert codes == [200, 200, 200]
        assert proc.wait(30) in (0, -signal.SIGTERM)  # uvicorn re-raises the signal once drained
    finally:
        if proc.poll() is None:
            proc.kill()


def test_api_key_cors_and_headers(lite_bundle, scene, tmp_path_factory, capsys):
    jpg, hm, om = scene
    proc, url = start_server(lite_bundle[0], api_key="s3cret", cors_origins="https://viewer.example")
    try:
        assert httpx.get(url + "/healthz").status_code == 200 and httpx.get(url + "/readyz").status_code == 200
        r = httpx.get(url + "/v1/objects")
        assert r.status_code == 401 and "API key" in r.json()["detail"]
        assert httpx.get(url + "/v1/objects", headers={"X-API-Key": "wrong"}).status_code == 401
        assert httpx.get(url + "/v1/objects", headers={"X-API-Key": "s3cret"}).status_code == 200
        r = httpx.get(url + "/v1/objects", headers={"Authorization": "Bearer s3cret",
                                                    "Origin": "https://viewer.example", "X-Request-ID": "abc-123"})
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://viewer.example"
        assert r.headers["x-request-id"] == "abc-123" and r.headers["x-content-type-options"] == "nosniff"
        assert "server" not in r.headers
        r = httpx.get(url + "/healthz", headers={"X-Request-ID": "bad id with spaces"})
        assert len(r.headers["x-request-id"]) == 32  # not echoed: a fresh one
        r = post(url, {"image": ("p.jpg", jpg, "image/jpeg")}, {"object": "stool"})
        assert r.status_code == 401
        # a browser: the preflight is answered before the key is asked for, and a 401 carries CORS
        r = httpx.options(url + "/v1/reconstruct", headers={"Origin": "https://viewer.example",
                                                             "Access-Control-Request-Method": "POST",
                                                             "Access-Control-Request-Headers": "x-api-key"})
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://viewer.example"
        r = httpx.get(url + "/v1/objects", headers={"Origin": "https://viewer.example"})
        assert r.status_code == 401 and r.headers["access-control-allow-origin"] == "https://viewer.example"
        # the page, the docs and the OpenAPI document load without the key; the document declares it
        for path in ("/", "/docs", "/docs-assets/swagger-ui.css"):
            assert httpx.get(url + path).status_code == 200, path
        doc = httpx.get(url + "/openapi.json").json()
        assert doc["components"]["securitySchemes"]["ApiKey"] == {"type": "apiKey", "in": "header", "name": "X-API-Key"}
        assert doc["paths"]["/v1/reconstruct"]["post"]["security"] == [{"ApiKey": []}, {"Bearer": []}]
        assert doc["paths"]["/healthz"]["get"]["security"] == []
        # the first-party clients: a clear message without the key, an answer with it
        from hoitg.cli import main
        from hoitg.service.batch import ServerRunner

        with pytest.raises(ConnectionError, match="needs an API key: pass --api-key"):
            ServerRunner(url)
        with pytest.raises(ConnectionError, match="refused the API key"):
            ServerRunner(url, api_key="wrong")
        assert "stool" in ServerRunner(url, api_key="s3cret").catalog_names
        d = tmp_path_factory.mktemp("predict-key")
        (d / "p.jpg").write_bytes(jpg)
        (d / "h.png").write_bytes(png(hm))
        (d / "o.png").write_bytes(png(om))
        args = ["predict", "--server", url, "--image", str(d / "p.jpg"), "--object", "stool", "--human-mask",
                str(d / "h.png"), "--object-mask", str(d / "o.png"), "--out", str(d / "out"), "--refine", "none"]
        assert main(args) == 2 and "needs an API key" in capsys.readouterr().err
        assert main(args + ["--api-key", "s3cret"]) == 0
        assert json.loads((d / "out" / "p.json").read_text())["object"]["name"] == "stool"
    finally:
        proc.terminate()
        proc.wait(10)
    proc, url = start_server(lite_bundle[0])
    try:
        r = httpx.get(url + "/v1/objects", headers={"Origin": "https://viewer.example"})
        assert r.status_code == 200 and "access-control-allow-origin" not in r.headers  # CORS off by default
    finally:
        proc.terminate()
        proc.wait(10)


def test_an_unexpected_error_is_a_json_500_with_the_request_id(lite_bundle):
    from fastapi.testclient import TestClient

    from hoitg.core.bundle.bundle import Bundle
    from hoitg.service.app import create_app
    from hoitg.service.settings import Settings

    app = create_app(Settings(export_dir=lite_bundle[0], warmup=False), Bundle.load(lite_bundle[0]))

    @app.get("/boom")
    async def boom():
        raise ZeroDivisionError("a bug")

    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get("/boom", headers={"X-Request-ID": "req-42"})
        assert r.status_code == 500 and r.headers["content-type"] == "application/json"
        assert "req-42" in r.json()["detail"] and r.headers["x-request-id"] == "req-42"
        for _ in range(50):
            if c.get("/readyz").status_code == 200:
                break
            time.sleep(0.1)
        m = c.get("/metrics").text
        assert 'hoitg_errors_total{code="500"} 1.0' in m


@pytest.mark.parametrize("kind", ["jpeg", "png"])
@pytest.mark.parametrize("orientation", range(1, 9))
def test_every_exif_orientation_of_jpeg_and_png_gives_the_upright_answer(scene, kind, orientation):
    """A photo stored turned, with the EXIF orientation that turns it upright (JPEG's APP1 or PNG's eXIf
    chunk), crops exactly as the upright photo does, with upright masks and, where the stored size differs
    (orientations 5-8), with masks of the stored size too."""
    from PIL import Image

    from hoitg.core.decode.image import orient_like_photo
    from hoitg.core.prepare import prepare_inputs

    jpg, hm, om = scene
    upright = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
    undo = {1: lambda a: a, 2: lambda a: a[:, ::-1], 3: lambda a: a[::-1, ::-1], 4: lambda a: a[::-1],
            5: lambda a: a.swapaxes(0, 1), 6: lambda a: np.rot90(a, 1), 7: lambda a: np.rot90(a, 2).swapaxes(0, 1),
            8: lambda a: np.rot90(a, -1)}[orientation]
    stored = np.ascontiguousarray(undo(upright))
    assert np.array_equal(orient_like_photo(stored, orientation), upright)  # the test's own inverse is right
    exif = Image.Exif()
    exif[0x0112] = orientation
    buf = io.BytesIO()
    Image.fromarray(stored[..., ::-1]).save(buf, "JPEG" if kind == "jpeg" else "PNG", exif=exif.tobytes(),
                                            **({"quality": 95} if kind == "jpeg" else {}))
    ref_photo = png(upright)
    masks = [(png(hm), png(om))]
    if orientation >= 5:
        masks.append((png(np.ascontiguousarray(undo(hm))), png(np.ascontiguousarray(undo(om)))))
    ref, ref_masks, _, _ = prepare_inputs(ref_photo, png(hm), png(om), None, None, "stool")
    for h_png, o_png in masks:
        prep, used, _, _ = prepare_inputs(buf.getvalue(), h_png, o_png, None, None, "stool")
        assert prep.image_size == ref.image_size == (W, H)
        assert np.allclose(prep.crop_box, ref.crop_box, atol=1e-6)
        assert np.array_equal(used[0], ref_masks[0]) and np.array_equal(used[1], ref_masks[1])
        # the pixels too (JPEG within its compression error)
        err = np.abs(prep.crop.astype(np.float32) - ref.crop.astype(np.float32))[:3].mean()
        assert err < (0.03 if kind == "jpeg" else 1e-6), err


def _raw(url, data: bytes, wait_s: float = 5.0, close_after_send: bool = False) -> bytes:
    """Send raw bytes on a fresh connection; -> what the server answered until it closed (or ``wait_s``)."""
    import socket

    host, port = url.split("//")[1].split(":")
    s = socket.create_connection((host, int(port)), timeout=wait_s)
    try:
        s.sendall(data)
        if close_after_send:
            return b""
        out = b""
        t_end = time.time() + wait_s
        while time.time() < t_end:
            try:
                got = s.recv(65536)
            except socket.timeout:
                break
            if not got:
                break
            out += got
        return out
    finally:
        s.close()


def _multipart(jpg, hm, om, boundary="hoitgb0undary"):
    parts = [("object", None, b"stool"), ("refine", None, b"none"), ("image", "p.jpg", jpg),
             ("human_mask", "h.png", png(hm)), ("object_mask", "o.png", png(om))]
    body = b""
    for name, fname, data in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{fname}"' if fname else "")
        body += f"--{boundary}\r\nContent-Disposition: {disp}\r\n\r\n".encode() + data + b"\r\n"
    return body + f"--{boundary}--\r\n".encode(), boundary


def _request(body: bytes, boundary: str, length: int | None = None, extra: str = "") -> bytes:
    return (f"POST /v1/reconstruct HTTP/1.1\r\nHost: t\r\nContent-Type: multipart/form-data; boundary={boundary}\r\n"
            f"Content-Length: {len(body) if length is None else length}\r\n{extra}\r\n").encode() + body


def test_slow_cut_and_oversized_uploads_are_answered_at_once_and_counted_apart(lite_bundle, scene):
    jpg, hm, om = scene
    proc, url = start_server(lite_bundle[0], header_timeout_s=1, body_timeout_s=1, max_upload_mb=2)
    try:
        body, b = _multipart(jpg, hm, om)
        ok = _raw(url, _request(body, b) + b"", wait_s=20)
        assert ok.startswith(b"HTTP/1.1 200"), ok[:200]
        # headers that never end: the connection is closed after about a second
        t = time.perf_counter()
        assert _raw(url, b"POST /v1/reconstruct HTTP/1.1\r\nHost: t\r\n", wait_s=10) == b""
        assert time.perf_counter() - t < 5
        # a body that stops coming: 408 after about a second
        t = time.perf_counter()
        got = _raw(url, _request(body[:1000], b, length=len(body)), wait_s=10)
        assert got.startswith(b"HTTP/1.1 408") and b"stalled" in got and time.perf_counter() - t < 5, got[:300]
        # a body cut inside object_mask, and one missing its closing boundary: 400 naming it
        cut = body[:len(body) - 200]
        for bad in (cut, body[:body.rindex(b"--" + b.encode() + b"--")]):
            got = _raw(url, _request(bad, b), wait_s=10)
            assert got.startswith(b"HTTP/1.1 400") and b"closing boundary" in got, got[:300]
        # declared far over the limit, with no body: 413 at once; with Expect: 100-continue, no 100 Continue
        t = time.perf_counter()
        got = _raw(url, _request(b"", b, length=999999999999), wait_s=10)
        assert got.startswith(b"HTTP/1.1 413") and time.perf_counter() - t < 5, got[:200]
        got = _raw(url, _request(b"", b, length=200 * 2**20, extra="Expect: 100-continue\r\n"), wait_s=10)
        assert got.startswith(b"HTTP/1.1 413") and b"100 Continue" not in got, got[:200]
        # a client gone mid-upload: counted as a disconnect, not as an error answer
        _raw(url, _request(body[:2000], b, length=len(body)), close_after_send=True)
        time.sleep(0.5)
        metrics = httpx.get(url + "/metrics").text
        assert 'hoitg_client_disconnects_total{endpoint="/v1/reconstruct"} 1.0' in metrics, metrics[-2000:]
        assert 'hoitg_errors_total{code="400"} 2.0' in metrics  # the two cut bodies above, not the disconnect
        # health probes answer HEAD; the server is fine after all of it
        for p in ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"):
            r = httpx.head(url + p)
            assert r.status_code == 200 and r.content == b"", p
    finally:
        proc.terminate()
        proc.wait(10)


def test_file_fields_sent_as_plain_form_parts_are_read(hostile, scene):
    _, url = hostile
    jpg, hm, om = scene
    as_files = post(url, {"image": ("p.jpg", jpg, "image/jpeg"), "human_mask": ("h.png", png(hm), "image/png"),
                          "object_mask": ("o.png", png(om), "image/png")}, {"object": "stool", "refine": "none"})
    plain = post(url, {"image": (None, jpg), "human_mask": (None, png(hm)), "object_mask": (None, png(om))},
                 {"object": "stool", "refine": "none"})
    assert plain.status_code == 200, plain.text[:300]
    assert plain.json()["masks"]["source"] == as_files.json()["masks"]["source"] == "given"
    assert np.allclose(plain.json()["object"]["translation"], as_files.json()["object"]["translation"], atol=1e-9)


@pytest.mark.parametrize("fmt", ["text", "json"])
def test_a_request_cannot_forge_a_log_line(lite_bundle, fmt):
    proc, url = start_server(lite_bundle[0], log_format=fmt)
    try:
        forged = "/v1/x%0d%0a2026-01-01 00:00:00,000 INFO hoitg.access [-]: POST /v1/reconstruct -> 200 in 1.0 ms"
        assert httpx.get(url + forged).status_code == 404
    finally:
        proc.terminate()
        proc.wait(10)
    lines = open(proc.log_path).read().splitlines()
    hit = [ln for ln in lines if "/v1/x" in ln]
    assert len(hit) == 1, hit  # the request's one line, whole
    assert not any(ln.startswith("2026-01-01") or "POST /v1/reconstruct -> 200" in ln and "/v1/x" not in ln
                   for ln in lines)
    if fmt == "json":
        assert json.loads(hit[0])["message"].startswith("GET /v1/x\r\n")
    else:
        assert "/v1/x\\x0d\\n2026-01-01" in hit[0]


def test_the_fast_jpeg_decoder_gives_opencvs_pixels_in_every_orientation():
    """simplejpeg (libjpeg-turbo) decodes JPEGs for the service: the pixels OpenCV's decoder gives, bit for bit,
    upright by each of the eight EXIF orientations as OpenCV turns them, at full size and reduced."""
    import io

    from PIL import Image

    from hoitg.core.decode.image import decode_image

    a = (np.random.default_rng(3).random((60, 88, 3)) * 255).astype(np.uint8)
    for orientation in range(1, 9):
        im = Image.fromarray(a)
        exif = im.getexif()
        exif[0x0112] = orientation
        buf = io.BytesIO()
        im.save(buf, "JPEG", exif=exif.tobytes(), quality=93)
        data = np.frombuffer(buf.getvalue(), np.uint8)
        for flag, reduce in ((cv2.IMREAD_COLOR, 1), (cv2.IMREAD_REDUCED_COLOR_2, 2), (cv2.IMREAD_REDUCED_COLOR_4, 4)):
            want = cv2.cvtColor(cv2.imdecode(data, flag), cv2.COLOR_BGR2RGB)
            got = decode_image(buf.getvalue(), reduce=reduce)
            assert got.shape == want.shape and np.array_equal(got, want), (orientation, reduce)
    # a PNG mask's header does not decode the file (PIL would, for its EXIF), yet a PNG with EXIF is turned
    from hoitg.core.decode.image import image_header

    im = Image.fromarray(a)
    exif = im.getexif()
    exif[0x0112] = 6
    buf = io.BytesIO()
    im.save(buf, "PNG", exif=exif.tobytes())
    assert image_header(buf.getvalue())[2] == 6
    buf = io.BytesIO()
    im.save(buf, "PNG")
    assert image_header(buf.getvalue())[2] == 1
