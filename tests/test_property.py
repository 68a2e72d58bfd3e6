"""A property-based run (Hypothesis) of the request path, in process: random photos, masks (empty, full
frame, tiny, of the wrong size), boxes, cameras (short and long focal lengths, odd intrinsics), keypoints,
contact parts and refine modes. Every answer is a 200 or a 4xx JSON naming what is wrong: never a 5xx."""
import json
import time

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hoitg.core.fit.refine import MODES

EXAMPLES = 300


@pytest.fixture(scope="module")
def client(lite_bundle):
    from fastapi.testclient import TestClient

    from hoitg.core.bundle.bundle import Bundle
    from hoitg.service.app import create_app
    from hoitg.service.settings import Settings

    app = create_app(Settings(export_dir=lite_bundle[0], warmup=False, request_timeout_s=120),
                     Bundle.load(lite_bundle[0]))
    with TestClient(app, raise_server_exceptions=False) as c:
        t_end = time.time() + 120  # start-up runs in the background; a busy machine takes longer
        while c.get("/readyz").status_code != 200:
            assert time.time() < t_end, c.get("/readyz").text
            time.sleep(0.1)
        yield c


def _mask(draw, w, h):
    kind = draw(st.sampled_from(["none", "rect", "empty", "full", "tiny", "wrong_size"]))
    if kind == "none":
        return None
    m = np.zeros((h, w), np.uint8)
    if kind == "rect":
        x0, y0 = draw(st.integers(0, w - 1)), draw(st.integers(0, h - 1))
        m[y0:y0 + draw(st.integers(1, h)), x0:x0 + draw(st.integers(1, w))] = 255
    elif kind == "full":
        m[:] = 255
    elif kind == "tiny":
        m[h // 2, w // 2] = 255
    elif kind == "wrong_size":
        m = np.full((h + 3, w), 255, np.uint8)
    return cv2.imencode(".png", m)[1].tobytes()


def _box(draw, w, h):
    return json.dumps([draw(st.integers(-w, 2 * w)), draw(st.integers(-h, 2 * h)), draw(st.integers(-5, 2 * w)),
                       draw(st.integers(-5, 2 * h))])


@st.composite
def requests(draw):
    w, h = draw(st.integers(48, 320)), draw(st.integers(48, 320))
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    img = cv2.GaussianBlur((rng.random((h, w, 3)) * 255).astype(np.uint8), (5, 5), 2)
    ext = draw(st.sampled_from([".jpg", ".png"]))
    files = {"image": ("p" + ext, cv2.imencode(ext, img)[1].tobytes())}
    for what in ("human_mask", "object_mask"):
        m = _mask(draw, w, h)
        if m is not None:
            files[what] = (what + ".png", m)
    data = {"object": draw(st.sampled_from(["stool", "chairblack", "basketball", "yogamat", "7", "sofa"])),
            "refine": draw(st.sampled_from(list(MODES) + ["ALL", "bogus"]))}
    if draw(st.booleans()):
        data["object_box"] = _box(draw, w, h)
    if draw(st.booleans()):
        data["bbox"] = _box(draw, w, h)
    cam = draw(st.sampled_from(["none", "focal", "intrinsics", "35mm"]))
    if cam == "focal":
        data["focal_px"] = str(draw(st.floats(0.5, 20000)))
    elif cam == "intrinsics":
        data["intrinsics"] = json.dumps([draw(st.floats(1, 5000)), draw(st.floats(1, 5000)),
                                         draw(st.floats(-w, 2 * w)), draw(st.floats(-h, 2 * h))])
    elif cam == "35mm":
        data["focal_35mm"] = str(draw(st.floats(1, 400)))
    if draw(st.booleans()):
        n = draw(st.sampled_from([17, 33, 5]))
        data["keypoints"] = json.dumps([[draw(st.floats(-0.2 * w, 1.2 * w)), draw(st.floats(-0.2 * h, 1.2 * h)),
                                         draw(st.floats(0, 1))] for _ in range(n)])
    if draw(st.booleans()):
        data["contact"] = ",".join(draw(st.lists(st.sampled_from(
            ["hands", "left_hand", "right_hand", "pelvis", "back", "feet", "none", "elbow"]), min_size=1, max_size=3)))
    return files, data


def test_no_request_is_answered_with_a_5xx(client):
    seen = {}

    @given(req=requests())
    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    def check(req):
        files, data = req
        r = client.post("/v1/reconstruct", files=files, data=data)
        assert r.status_code < 500, (r.status_code, r.text[:500], data)
        assert r.headers["content-type"] == "application/json"
        if r.status_code >= 400:
            assert r.json()["detail"], data
        seen[r.status_code] = seen.get(r.status_code, 0) + 1

    check()
    assert sum(seen.values()) >= EXAMPLES
    assert seen.get(200, 0) >= 30 and sum(v for k, v in seen.items() if 400 <= k < 500) >= 30, seen  # both kinds met
