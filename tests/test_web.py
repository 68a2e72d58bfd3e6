"""The web page at / in a real headless Chromium (Debian's), driven by Playwright."""
import os
import shutil

import cv2
import numpy as np
import pytest

from test_service import start_server

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def web_server(lite_bundle):
    proc, url = start_server(lite_bundle[0])
    yield url
    proc.terminate()
    proc.wait(10)


def need_chromium():
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is missing: .ci/run installs Debian's chromium package")
        pytest.skip("no chromium on this machine (apt-get install chromium)")


def launch(p):
    return p.chromium.launch(executable_path=CHROMIUM, args=[
        "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"])


def write_photo_and_mask(folder, img, hm, photo_name="photo.jpg"):
    """The photo (BGR) and the person's mask as files the page's inputs can take."""
    cv2.imwrite(str(folder / photo_name), img)
    cv2.imwrite(str(folder / "human.png"), hm)
    return folder / photo_name, folder / "human.png"


def open_with_files(p, url, photo, human_mask=None):
    """Chromium on the page, the catalog loaded, the photo (and a human mask) chosen."""
    browser = launch(p)
    page = browser.new_page()
    page.goto(url + "/")
    page.wait_for_function("document.querySelectorAll('#object option').length === 20")
    page.set_input_files("#image", str(photo))
    if human_mask is not None:
        page.set_input_files("#human_mask", str(human_mask))
    return browser, page


def canvas_pixels(page, canvas="viewer"):
    """The canvas' pixels as an RGB array (the WebGL canvas keeps its drawing buffer)."""
    import base64

    url = page.evaluate(f"() => document.getElementById('{canvas}').toDataURL('image/png')")
    img = cv2.imdecode(np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    return img[..., ::-1].astype(np.int32)


def projected_silhouette(answer, faces, size, scale):
    """Both meshes drawn with the answer's own camera (OpenCV pinhole, pixel centres at integers), at the
    canvas' scale: the reference the WebGL photo view must match."""
    (fx, fy), (cx, cy) = answer["camera"]["focal_px"], answer["camera"]["principal_px"]
    out = np.zeros(size, np.uint8)
    for part in ("human", "object"):
        v = np.asarray(answer[part]["vertices"])
        uv = np.stack([fx * v[:, 0] / v[:, 2] + cx, fy * v[:, 1] / v[:, 2] + cy], 1)
        uv = (uv + 0.5) * scale - 0.5  # the canvas' pixel centres
        tris = np.round(uv[faces[part]] * 16).astype(np.int32)
        cv2.fillPoly(out, list(tris), 1, lineType=cv2.LINE_8, shift=4)
    return out.astype(bool)


def test_upload_and_see_the_reconstruction(default_url, tiny_data, tmp_path):
    """A synthetic photo with its masks through the page: the photo view (three.js, the GLB's own camera with its
    principal point applied) draws the meshes where the answer projects them (within 1 px) and the person's blue
    where the person is; the free view (orbit controls, fit) draws both meshes whole; both downloads work."""
    need_chromium()
    import json

    import httpx
    from playwright.sync_api import sync_playwright

    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.model.data.dataset import SynthDataset

    img, hm, om, gt = SynthDataset(tiny_data).load_raw(0)
    name = load_catalog().names[int(gt["object_id"])]
    cv2.imwrite(str(tmp_path / "photo.png"), img[..., ::-1])
    cv2.imwrite(str(tmp_path / "human.png"), hm.astype(np.uint8) * 255)
    cv2.imwrite(str(tmp_path / "object.png"), om.astype(np.uint8) * 255)
    with sync_playwright() as p:
        browser, page = open_with_files(p, default_url, tmp_path / "photo.png", tmp_path / "human.png")
        page.set_input_files("#object_mask", str(tmp_path / "object.png"))
        page.select_option("#object", name)
        page.click("#run")
        page.wait_for_function("document.body.dataset.done === '1'", timeout=60000)
        status = page.inner_text("#status")
        assert f"object {name}" in status and "masks: given" in status
        assert page.locator("#masks img").count() == 2  # the masks it used
        assert page.get_attribute("#view_photo", "aria-pressed") == "true"
        shown = canvas_pixels(page)
        # the same request for the JSON with the vertices (the answers are deterministic)
        files = {k: (f"{k}.png", (tmp_path / f).read_bytes(), "image/png")
                 for k, f in (("image", "photo.png"), ("human_mask", "human.png"), ("object_mask", "object.png"))}
        a = httpx.post(default_url + "/v1/reconstruct", files=files, data={"object": name},
                       params={"include": "vertices"}, timeout=60).json()
        assert a["object"]["translation"] == page.evaluate("() => hoitg.answer.object.translation")
        faces = {"human": np.asarray(httpx.get(default_url + "/v1/body/faces").json()["faces"]),
                 "object": np.asarray(httpx.get(default_url + f"/v1/objects/{name}/mesh").json()["faces"])}
        h, w = img.shape[:2]
        scale = min(480 / w, 360 / h)
        assert shown.shape[:2] == (round(h * scale), round(w * scale))
        ref = projected_silhouette(a, faces, shown.shape[:2], scale)
        photo = cv2.resize(img, shown.shape[1::-1], interpolation=cv2.INTER_AREA).astype(np.int32)
        drawn = np.abs(shown - photo).max(-1) > 40  # the meshes cover the photo there
        # within 1 px: every drawn pixel is within 1 px of the answer's projection and back
        near = lambda m: cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # noqa: E731
        assert ref.sum() > 2000
        assert (drawn & ~near(ref)).sum() <= 0.002 * ref.sum(), (drawn & ~near(ref)).sum()
        assert (ref & ~near(drawn)).sum() <= 0.01 * ref.sum()
        # the principal point matters: it is off the photo's centre here (else the check above proves little)
        assert max(abs(a["camera"]["principal_px"][0] - w / 2), abs(a["camera"]["principal_px"][1] - h / 2)) > 5
        # the person's mesh (blue) is where the person is
        person = cv2.resize(hm.astype(np.uint8), shown.shape[1::-1], interpolation=cv2.INTER_NEAREST).astype(bool)
        blue = (shown[..., 2] > shown[..., 0] + 40) & drawn
        assert (blue & person).sum() > 0.5 * (blue.sum()) and (blue & person).sum() > 0.3 * person.sum()
        # the free view: both meshes, whole, after fit
        page.click("#view_free")
        page.click("#fit")
        free = canvas_pixels(page)
        bg = (np.abs(free - 244).max(-1) <= 3)
        blue = free[..., 2] > free[..., 0] + 40
        orange = free[..., 0] > free[..., 2] + 60
        assert blue.sum() > 3000 and orange.sum() > 200, (blue.sum(), orange.sum())
        assert bg[0].all() and bg[-1].all() and bg[:, 0].all() and bg[:, -1].all()  # nothing cut off
        # orbit: a drag turns the free view
        box = page.locator("#viewer").bounding_box()
        page.mouse.move(box["x"] + 200, box["y"] + 150)
        page.mouse.down()
        page.mouse.move(box["x"] + 300, box["y"] + 150, steps=8)
        page.mouse.up()
        assert np.abs(canvas_pixels(page) - free).max(-1).astype(bool).sum() > 1000
        # downloads
        with page.expect_download() as d:
            page.click("#dl_glb")
        glb = open(d.value.path(), "rb").read()
        assert glb[:4] == b"glTF" and d.value.suggested_filename == f"hoitg-{name}.glb"
        with page.expect_download() as d:
            page.click("#dl_json")
        got = json.load(open(d.value.path()))
        assert got["object"]["rotation"] == a["object"]["rotation"] and "glb_base64" not in got
        # the favicon is there
        assert httpx.get(default_url + "/favicon.ico").status_code == 200
        browser.close()


def test_drag_an_object_box_on_the_photo(web_server, tmp_path):
    """Dragging on the photo draws the object box; the request sends it and the object mask is cut
    out of it (GrabCut), next to the given human mask."""
    need_chromium()
    from playwright.sync_api import sync_playwright

    img = np.full((480, 640, 3), 200, np.uint8)
    img[220:380, 420:540] = (30, 30, 220)  # the object: a red block (BGR)
    img[100:420, 250:360] = (90, 120, 60)
    hm = np.zeros((480, 640), np.uint8)
    hm[100:420, 250:360] = 255
    files = write_photo_and_mask(tmp_path, img, hm, "photo.png")
    with sync_playwright() as p:
        browser, page = open_with_files(p, web_server, *files)
        page.wait_for_function("document.getElementById('overlay').getContext('2d')"
                               ".getImageData(10, 10, 1, 1).data[3] > 0")  # the photo is drawn
        box = page.locator("#overlay").bounding_box()
        # the 640x480 photo is shown at 0.75 in the 480x360 canvas: photo (400, 200) -> (560, 400)
        page.mouse.move(box["x"] + 300, box["y"] + 150)
        page.mouse.down()
        page.mouse.move(box["x"] + 360, box["y"] + 220, steps=5)
        page.mouse.move(box["x"] + 420, box["y"] + 300, steps=5)
        page.mouse.up()
        got = [float(v) for v in page.input_value("#object_box").split(",")]
        assert np.allclose(got, [400, 200, 160, 200], atol=1.5), got  # the canvas sits at a fractional pixel
        page.select_option("#object", "boxmedium")
        page.click("#run")
        page.wait_for_function("document.body.dataset.done === '1'", timeout=60000)
        assert "masks: given+object_box" in page.inner_text("#status")
        alts = [page.locator("#masks img").nth(k).get_attribute("alt") for k in range(2)]
        assert alts == ["human mask (given)", "object mask (object_box)"]
        browser.close()


def test_photo_only_shows_the_segmenter_masks(default_url, tiny_data):
    """The bundled default on an unseen synthetic photo in which the person model finds the
    person: the page shows the two masks it used, labelled with their source, and the warning
    that the object's mask comes from the synthetic-trained segmenter."""
    need_chromium()
    from playwright.sync_api import sync_playwright

    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.model.data.dataset import SynthDataset
    from hoitg.core.masks.person import PersonModel
    from hoitg.service.settings import default_export_dir

    b = Bundle.load(default_export_dir())
    files = b.manifest["person_model"]["files"]
    pm = PersonModel(b.root / files["detector"], b.root / files["landmarks"], threads=2)
    ds = SynthDataset(tiny_data)
    seen = [k for k in range(len(ds)) if pm.run(ds.load_raw(k)[0]) is not None]
    assert seen, "the person model finds no person in any of the six scenes"
    k = seen[0]
    name = load_catalog().names[int(np.load(tiny_data / "samples" / f"{k:06d}.npz")["object_id"])]
    with sync_playwright() as p:
        browser, page = open_with_files(p, default_url, tiny_data / "samples" / f"{k:06d}.jpg")
        page.select_option("#object", name)
        page.click("#run")
        page.wait_for_function("document.body.dataset.done === '1'", timeout=60000)
        assert "masks: person_model+bundled_segmenter" in page.inner_text("#status")
        alts = [page.locator("#masks img").nth(k).get_attribute("alt") for k in range(2)]
        assert alts == ["human mask (person_model)", "object mask (bundled_segmenter)"]
        warnings = page.locator("#warnings li").all_inner_texts()
        assert any("trained on synthetic renders" in w for w in warnings)
        assert page.locator("#warnings").is_visible()
        browser.close()


def test_docs_render_the_openapi_31_document(web_server):
    """/docs (Swagger UI 5, shipped in the wheel) reads FastAPI's OpenAPI 3.1 and lists the operations;
    its files come from this server, not a CDN."""
    need_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = launch(p)
        page = browser.new_page()
        outside = []
        page.on("request", lambda r: outside.append(r.url) if not r.url.startswith(web_server) else None)
        page.goto(web_server + "/docs")
        page.wait_for_selector(".opblock-summary-path", timeout=30000)
        paths = page.locator(".opblock-summary-path").all_inner_texts()
        assert {"/v1/reconstruct", "/v1/objects", "/healthz", "/metrics"} <= {x.strip() for x in paths}, paths
        assert "Unable to render" not in page.inner_text("body")
        assert page.locator(".version-stamp .version").first.inner_text().strip().startswith("OAS 3.1")
        assert not [u for u in outside if not u.startswith("data:")], outside
        browser.close()
