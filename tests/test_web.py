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
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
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


def test_upload_and_see_the_reconstruction(web_server, tmp_path):
    need_chromium()
    from playwright.sync_api import sync_playwright

    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((480, 640, 3)) * 255).astype(np.uint8), (7, 7), 2)
    hm = np.zeros((480, 640), np.uint8)
    hm[100:400, 250:380] = 255
    files = write_photo_and_mask(tmp_path, img, hm)
    with sync_playwright() as p:
        browser, page = open_with_files(p, web_server, *files)
        page.select_option("#object", "yogaball")
        page.click("#run")
        page.wait_for_function("document.body.dataset.done === '1'", timeout=60000)
        status = page.inner_text("#status")
        assert "object yogaball" in status and "masks: given" in status
        assert page.locator("#masks img").count() == 1  # the human mask it used
        # the 3D view was drawn: some pixels are not background
        painted = page.evaluate("""() => { const c = document.getElementById('viewer');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n; }""")
        assert painted > 1000
        # the GLB is in glTF's frame (-Z ahead); the page turns it back to the camera's (+Z ahead)
        zmin = page.evaluate("() => { const v = meshes.human.v; let m = Infinity; "
                             "for (let i = 2; i < v.length; i += 3) m = Math.min(m, v[i]); return m; }")
        assert zmin > 0
        page.screenshot(path=str(tmp_path / "page.png"))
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


def test_photo_only_shows_the_segmenter_masks(tiny_data):
    """The bundled default on an unseen synthetic photo in which the person model finds the
    person: the page shows the two masks it used, labelled with their source, and the warning
    that the object's mask comes from the synthetic-trained segmenter."""
    need_chromium()
    from playwright.sync_api import sync_playwright

    from hoitg.core.bundle import Bundle
    from hoitg.core.catalog import load_catalog
    from hoitg.model.data.dataset import SynthDataset
    from hoitg.core.person import PersonModel
    from hoitg.service.settings import default_export_dir

    b = Bundle.load(default_export_dir())
    files = b.manifest["person_model"]["files"]
    pm = PersonModel(b.root / files["detector"], b.root / files["landmarks"], threads=2)
    ds = SynthDataset(tiny_data)
    seen = [k for k in range(len(ds)) if pm.run(ds.load_raw(k)[0]) is not None]
    assert seen, "the person model finds no person in any of the six scenes"
    k = seen[0]
    name = load_catalog().names[int(np.load(tiny_data / "samples" / f"{k:06d}.npz")["object_id"])]
    proc, url = start_server(default_export_dir())
    try:
        with sync_playwright() as p:
            browser, page = open_with_files(p, url, tiny_data / "samples" / f"{k:06d}.jpg")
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
    finally:
        proc.terminate()
        proc.wait(10)
