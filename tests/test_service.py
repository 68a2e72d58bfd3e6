"""The HTTP service, driven through a real `hoitg serve` process."""
import base64
import io
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import cv2
import httpx
import numpy as np
import pytest
import trimesh

from hoitg.service.bench import spawn_server
from hoitg.core.masks.instances import rle_counts_to_string, rle_decode, rle_encode

W, H = 1920, 1080


def start_server(bundle, **env):
    # onnxruntime unless a test asks for another: the runtime choice (auto) measures at start-up
    return spawn_server(bundle, {"runtime": "ort", **env}, threads=2)


@pytest.fixture(scope="module")
def server(lite_bundle):
    proc, url = start_server(lite_bundle[0], max_batch=4, max_wait_ms=40, queue_size=16)
    yield url
    proc.terminate()
    proc.wait(10)


@pytest.fixture(scope="module")
def small_server(lite_bundle):
    proc, url = start_server(lite_bundle[0], max_batch=1, max_wait_ms=0, queue_size=1, max_upload_mb=1)
    yield url
    proc.terminate()
    proc.wait(10)


def png(a):
    return cv2.imencode(".png", a)[1].tobytes()


def blur_photo(w, h, seed, human_yx, object_yx):
    """A blurred-noise JPEG and two rectangle masks ([y0, y1, x0, x1] each)."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur((rng.random((h, w, 3)) * 255).astype(np.uint8), (9, 9), 3)
    masks = []
    for y0, y1, x0, x1 in (human_yx, object_yx):
        m = np.zeros((h, w), np.uint8)
        m[y0:y1, x0:x1] = 255
        masks.append(m)
    return cv2.imencode(".jpg", img)[1].tobytes(), masks[0], masks[1]


@pytest.fixture(scope="module")
def photo():
    return blur_photo(W, H, 0, (300, 900, 800, 1100), (600, 900, 1000, 1300))


def post(url, files, data, params=None, headers=None):
    return httpx.post(url + "/v1/reconstruct", files=files, data=data, params=params, headers=headers, timeout=60)


def test_json_answer_for_a_photo_with_masks(server, photo):
    jpg, hm, om = photo
    r = post(server, {"image": ("p.jpg", jpg, "image/jpeg"), "human_mask": ("h.png", png(hm), "image/png"),
                      "object_mask": ("o.png", png(om), "image/png")}, {"object": "chairblack"}, {"include": "glb"})
    assert r.status_code == 200, r.text
    a = r.json()
    rot = np.array(a["object"]["rotation"])
    assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) and np.linalg.det(rot) == pytest.approx(1, abs=1e-4)
    assert a["object"]["name"] == "chairblack" and a["object"]["id"] == 7 and len(a["object"]["translation"]) == 3
    assert a["masks"]["source"] == "given" and a["camera"]["image_size"] == [W, H]
    # the crop is the union box (800..1300 x 300..900), squared and expanded 1.3x
    x0, y0, side = a["crop_box_px"]
    assert side == pytest.approx(600 * 1.3) and x0 + side / 2 == pytest.approx(1050) and y0 + side / 2 == pytest.approx(600)
    assert a["camera"]["focal_px"][0] == pytest.approx(1000 * side / 256)
    assert a["camera"]["principal_px"] == pytest.approx([1050, 600])
    assert set(a["timings_ms"]) >= {"decode", "preprocess", "inference", "postprocess", "total"}
    assert a["model"]["trained"] is False and a["human"]["vertex_count"] == 13718
    scene = trimesh.load(io.BytesIO(base64.b64decode(a["glb_base64"])), file_type="glb")
    assert set(scene.geometry) == {"human", "object"}
    obj = scene.geometry["object"].vertices
    # the GLB object is the template placed by R, T
    from hoitg.core.bundle.catalog import load_catalog

    tmpl = load_catalog()["chairblack"].vertices
    # (in glTF's frame: the camera frame turned 180 degrees about X)
    assert np.allclose(obj, (tmpl @ rot.T + np.array(a["object"]["translation"])) * [1, -1, -1], atol=1e-4)


def test_glb_by_accept_header_and_extras(server, photo):
    jpg, _, _ = photo
    r = post(server, {"image": ("p.jpg", jpg, "image/jpeg")}, {"object": "3"}, headers={"Accept": "model/gltf-binary"})
    assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
    length = int.from_bytes(r.content[12:16], "little")
    tree = json.loads(r.content[20:20 + length])
    assert tree["extras"]["object"] == "boxlong" and len(tree["extras"]["camera"]["focal_px"]) == 2
    assert {m["name"] for m in tree["meshes"]} == {"human", "object"}


def test_without_masks_is_the_no_segmentation_mode(server, photo):
    jpg, _, _ = photo
    a = post(server, {"image": ("p.jpg", jpg, "image/jpeg")}, {"object": "yogaball"}).json()
    assert a["masks"]["source"] == "none"
    assert a["crop_box_px"][2] == pytest.approx(W * 1.3)  # the whole image


def test_projection_matches_the_crop_camera(server, photo):
    """Joints projected with the returned intrinsics land where the 256-crop camera puts them."""
    jpg, hm, om = photo
    a = post(server, {"image": ("p.jpg", jpg, "image/jpeg"), "human_mask": ("h.png", png(hm), "image/png")},
             {"object": "stool"}).json()
    j = np.array(a["human"]["joints"])
    f, c = np.array(a["camera"]["focal_px"]), np.array(a["camera"]["principal_px"])
    uv = j[:, :2] / j[:, 2:] * f + c
    x0, y0, side = a["crop_box_px"]
    px256 = j[:, :2] / j[:, 2:] * 1000 + 128
    assert np.allclose(uv, np.array([x0, y0]) + px256 * side / 256, atol=1e-3)


def test_instances_in_all_encodings_equal_png_masks(server, photo):
    jpg, hm, om = photo
    base = post(server, {"image": ("p.jpg", jpg, "image/jpeg"), "human_mask": ("h.png", png(hm), "image/png"),
                         "object_mask": ("o.png", png(om), "image/png")}, {"object": "chairblack"}).json()
    rle_h, rle_o = rle_encode(hm > 0), rle_encode(om > 0)
    comp = lambda r: {"size": r["size"], "counts": rle_counts_to_string(r["counts"])}  # noqa: E731
    polys = lambda m: [[float(v) for v in (x0, y0, x1, y0, x1, y1, x0, y1)]  # noqa: E731
                       for ys, xs in [np.nonzero(m)] for x0, x1, y0, y1 in [(xs.min(), xs.max(), ys.min(), ys.max())]]
    variants = {
        "rle": (rle_h, rle_o), "coco-string": (comp(rle_h), comp(rle_o)), "polygons": (polys(hm), polys(om)),
    }
    for name, (sh, so) in variants.items():
        insts = [{"label": "person", "score": 0.9, "bbox": [800, 300, 300, 600], "segmentation": sh},
                 {"label": "chair", "score": 0.8, "bbox": [1000, 600, 300, 300], "segmentation": so},
                 {"label": "cup", "score": 0.99, "bbox": [0, 0, 50, 50],
                  "segmentation": [[0, 0, 40, 0, 40, 40, 0, 40]]}]
        a = post(server, {"image": ("p.jpg", jpg, "image/jpeg")}, {"object": "chairblack",
                                                                   "instances": json.dumps(insts)}).json()
        assert a["masks"]["source"] == "instances", name
        assert np.allclose(a["object"]["rotation"], base["object"]["rotation"], atol=1e-5), name
        assert np.allclose(a["object"]["translation"], base["object"]["translation"], atol=1e-5), name


def test_rle_string_round_trip():
    rng = np.random.default_rng(3)
    m = rng.random((37, 53)) > 0.7
    r = rle_encode(m)
    assert np.array_equal(rle_decode(r), m)
    assert np.array_equal(rle_decode({"size": r["size"], "counts": rle_counts_to_string(r["counts"])}), m)
    # a known COCO string: 3 background, 2 foreground, 5 background in a 2x5 image
    assert rle_counts_to_string([3, 2, 5]) == "325"


def test_error_codes_and_messages(server, photo, small_server):
    jpg, hm, om = photo
    img = {"image": ("p.jpg", jpg, "image/jpeg")}
    cases = [
        (post(server, {"image": ("p.jpg", jpg[:5000], "image/jpeg")}, {"object": "stool"}), 400, "corrupt"),
        (post(server, img, {"object": "sofa"}), 404, "valid names: backpack"),
        (post(server, {"image": ("p.gif", b"GIF89a....", "image/gif")}, {"object": "stool"}), 415, "JPEG or PNG"),
        (post(server, dict(img, human_mask=("h.png", png(hm[:500]), "image/png")), {"object": "stool"}), 422,
         "must have the image's size"),
        (post(server, dict(img, human_mask=("h.png", png(hm * 0), "image/png")), {"object": "stool"}), 422, "empty"),
        (post(server, img, {"object": "stool", "bbox": "[1, 2, 3]"}), 422, "bbox"),
        (post(server, img, {"object": "stool", "bbox": "[5000, 10, 30, 30]"}), 422, "outside"),
        (post(server, img, {"object": "stool", "bbox": "[0, 0, 1e308, 1e308]"}), 422, "more than 10 times"),
        (post(server, img, {"object": "stool", "object_box": "[0, 0, 1e308, 1e308]"}), 422, "object_box"),
        (post(server, img, {"object": "stool", "instances": "[{oops"}), 422, "not valid JSON"),
        (post(server, img, {}), 422, "object"),
        (post(small_server, {"image": ("p.png", b"\x89PNG\r\n\x1a\n" + bytes(2 << 20), "image/png")},
              {"object": "stool"}), 413, "limit"),
    ]
    for r, code, text in cases:
        assert r.status_code == code, (code, r.text)
        assert text in r.json()["detail"], (code, r.json())
    assert httpx.get(server + "/readyz").status_code == 200


def test_huge_image_dimensions_are_413(server):
    big = cv2.imencode(".png", np.zeros((7500, 7000), np.uint8))[1].tobytes()  # 52.5 MP (over 50), a small file
    r = post(server, {"image": ("b.png", big, "image/png")}, {"object": "stool"})
    assert r.status_code == 413 and "megapixels" in r.json()["detail"]


def test_concurrent_requests_are_micro_batched(server, photo):
    jpg, _, _ = photo
    with ThreadPoolExecutor(6) as ex:
        answers = list(ex.map(lambda i: post(server, {"image": ("p.jpg", jpg, "image/jpeg")}, {"object": str(i % 20)}),
                              range(6)))
    assert all(r.status_code == 200 for r in answers)
    assert max(r.json()["timings_ms"]["ort_batch"] for r in answers) > 1
    metrics = httpx.get(server + "/metrics").text
    assert "hoitg_inference_batch_size_bucket" in metrics and 'hoitg_stage_latency_seconds_count{stage="inference"}' in metrics


def test_full_queue_answers_503_with_retry_after(small_server, photo):
    jpg, _, _ = photo
    with ThreadPoolExecutor(8) as ex:
        answers = list(ex.map(lambda i: post(small_server, {"image": ("p.jpg", jpg, "image/jpeg")}, {"object": "stool"}),
                              range(8)))
    codes = [r.status_code for r in answers]
    assert 200 in codes and 503 in codes
    busy = next(r for r in answers if r.status_code == 503)
    assert busy.headers["retry-after"] and "busy" in busy.json()["detail"]
    assert httpx.get(small_server + "/readyz").status_code == 200


def test_catalog_health_and_docs(server):
    objs = httpx.get(server + "/v1/objects").json()
    assert [o["name"] for o in objs][:3] == ["backpack", "basketball", "boxlarge"]
    assert np.array(objs[18]["keypoints"]).shape == (64, 3) and objs[18]["extents_m"][0] == pytest.approx(0.65, abs=0.01)
    assert httpx.get(server + "/healthz").json() == {"status": "alive"}
    assert httpx.get(server + "/openapi.json").json()["paths"]["/v1/reconstruct"]
    assert "HOI-TG" in httpx.get(server + "/").text


def test_the_service_side_never_imports_torch():
    code = ("import sys, hoitg.service.app, hoitg.service.batch, hoitg.service.bench, hoitg.core.common.render, hoitg.cli; "
            "assert 'torch' not in sys.modules, 'torch was imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_crop_follows_the_bundles_preprocessing(lite_bundle, photo, tmp_path):
    """A bundle made with another box expansion is served with its own: the service reads the
    manifest's preprocessing, not a constant of its own."""
    import shutil

    from hoitg.core.bundle.bundle import write_manifest

    b = tmp_path / "wide"
    shutil.copytree(lite_bundle[0], b)
    manifest = json.loads((b / "manifest.json").read_text())
    manifest["preprocessing"]["box_expansion"] = 1.5
    write_manifest(b, manifest)
    jpg, hm, om = photo
    proc, url = start_server(b)
    try:
        a = post(url, {"image": ("p.jpg", jpg, "image/jpeg"), "human_mask": ("h.png", png(hm), "image/png"),
                       "object_mask": ("o.png", png(om), "image/png")}, {"object": "stool", "refine": "none"}).json()
    finally:
        proc.terminate()
        proc.wait(10)
    x0, y0, side = a["crop_box_px"]
    assert side == pytest.approx(600 * 1.5) and x0 + side / 2 == pytest.approx(1050)  # 1.3 would give 780


def test_routes_take_the_state_as_an_overridable_dependency(lite_bundle):
    """The routes read the server's state through ``get_state``; a test (or an embedding app)
    replaces it with ``dependency_overrides``: here a state still starting up and one that failed."""
    from fastapi.testclient import TestClient

    from hoitg.core.bundle.bundle import Bundle
    from hoitg.service.app import create_app
    from hoitg.service.settings import Settings
    from hoitg.service.state import State, get_state

    settings = Settings(export_dir=lite_bundle[0], warmup=False)
    app = create_app(settings, Bundle.load(lite_bundle[0]))
    fake = State(settings)
    fake.phase = "opening the segmenters (test)"
    app.dependency_overrides[get_state] = lambda: fake
    with TestClient(app) as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json() == {"detail": "not ready: opening the segmenters (test)"}
        assert c.get("/v1/objects").status_code == 503  # the fake has no bundle yet
        fake.error = "BundleError: made up"
        assert "start-up failed (BundleError: made up)" in c.get("/readyz").json()["detail"]
        del app.dependency_overrides[get_state]
        assert len(c.get("/v1/objects").json()) == len(Bundle.load(lite_bundle[0]).catalog)  # the real state


def test_the_batcher_hands_each_request_its_slice_and_the_batch():
    """Three requests submitted together ride one call: each gets its own row of every output and
    the batch they shared (size 3, the call's time); a lone request after them rides alone."""
    import asyncio
    import time as _time

    from hoitg.service.batcher import BatchInfo, MicroBatcher

    class Doubling:  # a runtime: outputs are functions of the inputs, so the slices are checkable
        calls = []

        def run(self, crops, ids):
            self.calls.append(len(ids))
            _time.sleep(0.01)
            return {"twice": crops * 2, "ids": ids.copy()}

    async def go():
        b = MicroBatcher(Doubling(), max_batch=4, max_wait_ms=50, queue_size=8)
        b.start()
        outs = await asyncio.gather(*(b.submit(np.full((2,), k, np.float32), 10 + k) for k in range(3)))
        lone = await b.submit(np.ones(2, np.float32), 99)
        await b.stop()
        return outs, lone

    outs, lone = asyncio.run(go())
    for k, (out, info) in enumerate(outs):
        assert np.array_equal(out["twice"], np.full(2, 2.0 * k)) and int(out["ids"]) == 10 + k
        assert isinstance(info, BatchInfo) and info.size == 3 and info.inference_s >= 0.01
    assert lone[1].size == 1 and Doubling.calls == [3, 1]


def test_contact_field_is_used_and_checked(server, photo):
    """The request's contact parts replace the ones found from the photo; a part that is not one is a 422
    naming it."""
    jpg, hm, om = photo
    files = {"image": ("p.jpg", jpg, "image/jpeg"), "human_mask": ("h.png", png(hm), "image/png"),
             "object_mask": ("o.png", png(om), "image/png")}
    r = post(server, files, {"object": "chairblack", "contact": "pelvis,left_hand", "refine": "object"})
    assert r.status_code == 200, r.text
    fit = r.json()["refine"]["object_fit"]
    assert fit["contact_parts"] == ["left_hand", "pelvis"] and fit["contact_source"] == "request"
    assert fit["chosen"] in ("network", "search") and fit["hypotheses"] > 200
    r = post(server, files, {"object": "chairblack", "contact": "pelvis,elbow"})
    assert r.status_code == 422 and "not 'elbow'" in r.json()["detail"]
