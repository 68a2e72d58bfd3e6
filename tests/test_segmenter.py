"""Masks when a request has none: the bundled segmenter, external Detectron-style ONNX
instance segmenters, and the order the service tries them in."""
import base64
import json
import shutil

import cv2
import httpx
import numpy as np
import pytest
import torch

from hoitg.core.masks.segment import (ExternalConfig, ExternalSegmenter, SegmenterError, _main_parts, letterbox,
                                   paste_box_mask, unletterbox)
from test_service import png, post, start_server

W, H = 640, 480
PERSON = (slice(100, 400), slice(200, 300))  # red
BACKPACK = (slice(250, 380), slice(290, 380))  # blue, next to the person
CHAIR = (slice(20, 120), slice(500, 620))  # green, far away, the highest score


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(1)
    img = (rng.random((H, W, 3)) * 90).astype(np.uint8)  # RGB
    img[PERSON] = (230, 30, 30)
    img[BACKPACK] = (30, 30, 230)
    img[CHAIR] = (30, 230, 30)
    # the visible pixels of each (the backpack occludes the person's edge)
    masks = [(img == (230, 30, 30)).all(-1), (img == (30, 30, 230)).all(-1)]
    return img, masks


class FakeMaskRCNN(torch.nn.Module):
    """Detectron2's exported interface (one CHW BGR 0..255 image in; boxes, classes, scores,
    masks out) with masks made by thresholding the colour channels."""

    def __init__(self, per_box: bool = False):
        super().__init__()
        self.per_box = per_box
        boxes = [[200, 100, 300, 400], [500, 20, 620, 120], [290, 250, 380, 380]]  # person, chair, backpack
        self.register_buffer("boxes", torch.tensor(boxes, dtype=torch.float32))
        self.register_buffer("classes", torch.tensor([0, 56, 24]))
        self.register_buffer("scores", torch.tensor([0.9, 0.95, 0.8]))

    def forward(self, image):
        b, g, r = image[0], image[1], image[2]
        masks = torch.stack([r > 128, g > 128, b > 128]).float()[:, None]  # [3,1,H,W]
        if self.per_box:
            masks = torch.ones(3, 1, 28, 28) + 0 * masks.mean()
        return self.boxes + 0 * image.mean(), self.classes, self.scores, masks


def export_fake(path, per_box=False):
    torch.onnx.export(FakeMaskRCNN(per_box), (torch.zeros(3, H, W),), str(path), input_names=["image"],
                      output_names=["pred_boxes", "pred_classes", "scores", "pred_masks"],
                      dynamic_axes={"image": {1: "h", 2: "w"}}, opset_version=17, dynamo=False)
    return path


def test_letterbox_round_trip():
    img = np.zeros((480, 640, 3), np.uint8)
    x, inner = letterbox(img, 192)
    assert x.shape == (3, 192, 192) and inner == (144, 192)
    logits = -np.ones((192, 192), np.float32)
    logits[36:108, 48:144] = 1  # a quarter-to-three-quarters box of the inner image
    m = unletterbox(logits, inner, img.shape)
    ys, xs = np.nonzero(m)
    assert abs(ys.min() - 120) <= 2 and abs(ys.max() - 359) <= 2 and abs(xs.min() - 160) <= 2 and abs(xs.max() - 479) <= 2


def test_paste_box_mask_fills_its_box():
    m = paste_box_mask(np.ones((28, 28)), np.array([10.0, 20.0, 50.0, 40.0]), (60, 80), 0.5)
    expected = np.zeros((60, 80), bool)
    expected[20:40, 10:50] = True
    assert np.array_equal(m, expected)
    # a box that leaves the image is clipped, not an error
    m = paste_box_mask(np.ones((28, 28)), np.array([-10.0, 50.0, 20.0, 70.0]), (60, 80), 0.5)
    assert m[50:60, 0:20].all() and m.sum() == 200


def test_external_segmenter_picks_person_and_requested_object(tmp_path, scene):
    img, (hm, om) = scene
    seg = ExternalSegmenter(export_fake(tmp_path / "mrcnn.onnx"))
    insts = seg.instances(img)
    assert [i["label"] for i in insts] == ["person", "chair", "backpack"]
    human, obj = seg(img, 0, "backpack")
    assert np.array_equal(human, hm) and np.array_equal(obj, om)
    # a catalog object COCO has no class for: the overlap with the person beats the higher score far away
    human, obj = seg(img, 0, "yogaball")
    assert np.array_equal(obj, om)
    # the user maps a catalog name to a class: the label match wins over the overlap
    seg.cfg.object_labels = {"chairblack": "chair"}
    _, obj = seg(img, 7, "chairblack")
    assert obj[CHAIR].all() and obj.sum() == obj[CHAIR].size


def test_external_per_box_masks(tmp_path, scene):
    img, (hm, om) = scene
    seg = ExternalSegmenter(export_fake(tmp_path / "mrcnn_box.onnx", per_box=True))
    human, obj = seg(img, 0, "backpack")
    box_h, box_o = np.zeros_like(hm), np.zeros_like(om)  # the fake's boxes are the painted rectangles
    box_h[PERSON], box_o[BACKPACK] = True, True
    assert np.array_equal(human, box_h) and np.array_equal(obj, box_o)


def test_external_config_errors(tmp_path):
    bad = tmp_path / "cfg.json"
    bad.write_text(json.dumps({"layuot": "chw"}))
    with pytest.raises(SegmenterError, match="unknown keys \\['layuot'\\]"):
        ExternalConfig.load(bad)
    bad.write_text(json.dumps({"outputs": {"boxes": "b", "classes": "c", "scores": "s", "masks": "nope"}}))
    path = export_fake(tmp_path / "m.onnx")
    with pytest.raises(SegmenterError, match="no output 'b'"):
        ExternalSegmenter(path, ExternalConfig.load(bad))
    with pytest.raises(SegmenterError, match="not found"):
        ExternalSegmenter(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(SegmenterError, match="could not be loaded as an ONNX model"):
        ExternalSegmenter(tmp_path / "junk.onnx")


def test_segmenter_trains_and_exports_with_parity(tiny_data, lite_bundle, tmp_path):
    from hoitg.core.bundle.bundle import Bundle, BundleError
    from hoitg.model.training.segmenter import export_segmenter, load_segmenter, train_segmenter
    from hoitg.core.masks.segment import BundledSegmenter

    s = train_segmenter(tiny_data, tmp_path / "run", max_steps=40, batch_size=4, lr=3e-3, progress=False)
    losses = np.loadtxt(tmp_path / "run" / "log.csv", delimiter=",", skiprows=1, usecols=2)
    assert s["steps"] == 40 and losses[-8:].mean() < 0.9 * losses[:8].mean()
    bundle_dir = tmp_path / "bundle"
    shutil.copytree(lite_bundle[0], bundle_dir)
    meta = export_segmenter(tmp_path / "run" / "segmenter.pt", bundle_dir)
    assert meta["parity_max_abs_logit"] < 1e-3
    bundle = Bundle.load(bundle_dir)
    assert "segmenter.onnx" in bundle.manifest["files"] and bundle.path("segmenter").is_file()
    # the ONNX segmenter behind the service equals the torch network on a real image
    img = cv2.cvtColor(cv2.imread(str(tiny_data / "samples" / "000000.jpg")), cv2.COLOR_BGR2RGB)
    oid = int(np.load(tiny_data / "samples" / "000000.npz")["object_id"])
    x, inner = letterbox(img, 192)
    with torch.no_grad():
        ref = load_segmenter(tmp_path / "run" / "segmenter.pt")(torch.from_numpy(x[None]), torch.tensor([oid]))[0].numpy()
    seg = BundledSegmenter(bundle.path("segmenter"), bundle.manifest["segmenter"])
    # the logits themselves agree to float noise ...
    feed = {"image": x[None], "object_id": np.array([oid], np.int64)}
    if seg.person_input:  # the torch call above sent no person mask: zeros, as the service does
        feed["human_mask"] = np.zeros((1, 1, seg.size, seg.size), np.float32)
    onnx_logits = seg.session.run(None, feed)[0][0]
    diff = float(np.abs(onnx_logits - ref).max())
    assert diff < 1e-3 * max(1.0, float(np.abs(ref).max()))
    # ... and the served masks equal the torch network's everywhere except pixels whose (upsampled,
    # linearly interpolated, so no further from it than the logits are) logit lies within that noise of
    # the threshold: those may fall either way on any CPU kind (AVX2 and AVX-512 kernels sum differently)
    got = seg(img, oid)
    band = 2 * diff + 1e-5
    for k in range(2):
        logit = cv2.resize(np.ascontiguousarray(ref[k][:inner[0], :inner[1]], np.float32), (img.shape[1], img.shape[0]),
                           interpolation=cv2.INTER_LINEAR)
        exp = _main_parts(logit > 0)
        sure = np.abs(logit) > band
        if got[k] is None:
            assert not exp[sure].any()
        else:
            assert (got[k] != exp)[sure].mean() < 1e-4
    # a changed segmenter.onnx is refused by name
    with open(bundle_dir / "segmenter.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(BundleError, match="segmenter.onnx does not match its SHA-256"):
        Bundle.load(bundle_dir)


@pytest.fixture(scope="module")
def seg_bundle(tiny_data, lite_bundle, tmp_path_factory):
    """The random lite bundle with a segmenter trained a few steps (its masks are not empty)."""
    from hoitg.model.training.segmenter import export_segmenter, train_segmenter

    tmp = tmp_path_factory.mktemp("segbundle")
    train_segmenter(tiny_data, tmp / "run", max_steps=30, batch_size=4, lr=3e-3, progress=False)
    shutil.copytree(lite_bundle[0], tmp / "bundle")
    export_segmenter(tmp / "run" / "segmenter.pt", tmp / "bundle")
    return tmp / "bundle"


def test_service_mask_order(seg_bundle, tmp_path, scene):
    """given masks > instances > the configured external segmenter > the bundled one > none."""
    img, (hm, om) = scene
    photo = png(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))  # lossless: the fake's colour thresholds are exact
    fake = export_fake(tmp_path / "mrcnn.onnx")
    image = {"image": ("s.png", photo, "image/png")}
    masks = {"human_mask": ("h.png", png(hm.astype(np.uint8) * 255), "image/png"),
             "object_mask": ("o.png", png(om.astype(np.uint8) * 255), "image/png")}
    proc, url = start_server(seg_bundle, segmenter=fake)
    try:
        ready = httpx.get(url + "/readyz").json()
        assert ready["segmenters"] == ["external_segmenter", "bundled_segmenter"]
        given = post(url, {**image, **masks}, {"object": "backpack"}).json()
        assert given["masks"]["source"] == "given"
        ext = post(url, image, {"object": "backpack"}, params={"return_masks": "1"}).json()
        assert ext["masks"]["source"] == "external_segmenter" and ext["timings_ms"]["segment"] > 0
        assert np.allclose(ext["object"]["rotation"], given["object"]["rotation"], atol=1e-5)
        assert np.allclose(ext["object"]["translation"], given["object"]["translation"], atol=1e-5)
        got = cv2.imdecode(np.frombuffer(base64.b64decode(ext["masks"]["object_png"]), np.uint8), 0)
        assert np.array_equal(got > 127, om)
        # only the human mask given: the object's comes from the segmenter
        part = post(url, {**image, "human_mask": masks["human_mask"]}, {"object": "backpack"}).json()
        assert part["masks"] == {"source": "given+external_segmenter", "human": "given",
                                 "object": "external_segmenter", "segment_ms": part["masks"]["segment_ms"],
                                 "confidence": {"human": 1.0, "object": None}, "work_scale": 1}
    finally:
        proc.terminate()
        proc.wait(10)
    proc, url = start_server(seg_bundle)
    try:
        a = post(url, image, {"object": "backpack"}).json()
        assert a["masks"]["source"] == "bundled_segmenter"
    finally:
        proc.terminate()
        proc.wait(10)
    proc, url = start_server(seg_bundle, bundled_segmenter="false")
    try:
        assert post(url, image, {"object": "backpack"}).json()["masks"]["source"] == "none"
    finally:
        proc.terminate()
        proc.wait(10)


def test_serve_refuses_a_bad_segmenter(seg_bundle, tmp_path):
    with pytest.raises(RuntimeError, match="external segmenter .*missing.onnx not found"):
        start_server(seg_bundle, segmenter=tmp_path / "missing.onnx")


def test_evaluate_through_the_service_path_matches_torch(tiny_data, lite_bundle, lite_net, seg_bundle, tmp_path):
    """``evaluate --export`` (camera frame, the service's crop and answer) and ``--checkpoint``
    (torch, pelvis-relative) score the same weights alike; predicted masks report their IoU."""
    from hoitg.model.training.evaluate import evaluate

    torch.save({"model": lite_net.state_dict()}, tmp_path / "net.pt")
    a = evaluate(tiny_data, export=lite_bundle[0], masks="gt")
    b = evaluate(tiny_data, checkpoint=tmp_path / "net.pt", masks="gt")
    assert a["n"] == b["n"] == 6
    for k in ("cd_human_cm", "cd_object_cm", "contact_precision", "contact_recall", "object_rotation_error_deg",
              "object_translation_error_cm"):
        assert a[k] == pytest.approx(b[k], abs=0.05 if k.startswith(("cd", "object")) else 0.02), k
    # the translation error's parts: along the camera's axis and across it (each row's error is the
    # hypotenuse of the two, so the means obey max(depth, lateral) <= total <= depth + lateral)
    t, dz, lat = (a[f"object_translation_error{s}_cm"] for s in ("", "_depth", "_lateral"))
    assert max(dz, lat) <= t + 1e-9 and t <= dz + lat + 1e-9 and dz > 0 and lat > 0
    p = evaluate(tiny_data, export=seg_bundle, masks="predicted")
    assert p["segmenters"] == ["bundled_segmenter"] and 0 <= p["mask_iou_human"] <= 1 and p["segmenter_ms"] > 0
    with pytest.raises(ValueError, match="no segmenter.onnx"):
        evaluate(tiny_data, export=lite_bundle[0], masks="predicted")


def test_batch_cli_uses_the_segmenter_chain(seg_bundle, tmp_path, scene):
    from hoitg.service.batch import LocalRunner, Row

    img, _ = scene
    cv2.imwrite(str(tmp_path / "s.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    fake = export_fake(tmp_path / "mrcnn.onnx")
    row = Row("s", str(tmp_path / "s.png"), "backpack")
    got = {}
    for name, seg in (("bundled", None), ("external", {"external": fake}), ("off", {"use_bundled": False})):
        runner = LocalRunner(seg_bundle, threads=1, batch_size=1, seg=seg)
        (_, answer, _, err, _), = list(runner.run([row]))
        assert err is None
        got[name] = answer["masks"]["source"]
    assert got == {"bundled": "bundled_segmenter", "external": "external_segmenter", "off": "none"}


def test_the_bundled_default_segments_unseen_scenes(tiny_data):
    """The shipped segmenter on appearance-randomised scenes of a seed it was not trained on (seed 5;
    training used 101): the person alone, and the object given the true person mask (its fourth
    input, as the person model gives it in the service)."""
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.model.data.dataset import SynthDataset
    from hoitg.model.training.segmenter import iou
    from hoitg.core.masks.segment import BundledSegmenter
    from hoitg.service.settings import default_export_dir

    bundle = Bundle.load(default_export_dir())
    assert bundle.path("segmenter") is not None, "the default bundle ships segmenter.onnx"
    assert bundle.manifest["segmenter"]["person_mask_input"] is True
    seg = BundledSegmenter(bundle.path("segmenter"), bundle.manifest["segmenter"])
    ds = SynthDataset(tiny_data)
    ious = []
    for i in range(len(ds)):
        img, hm, om, meta = ds.load_raw(i)
        gt = [m if m is not None else np.zeros(img.shape[:2], bool) for m in (hm, om)]  # load_raw: None = empty
        alone = seg.run(img, int(meta["object_id"]))[0]
        hinted = seg.run(img, int(meta["object_id"]), hm)[0]
        ious.append([iou(alone[0] if alone[0] is not None else np.zeros_like(gt[0]), gt[0]),
                     iou(hinted[1] if hinted[1] is not None else np.zeros_like(gt[1]), gt[1])])
    ious = np.array(ious).mean(0)
    assert ious[0] > 0.6 and ious[1] > 0.55, ious
