"""The person model (MediaPipe BlazePose converted to ONNX), photo-only requests on a real photo,
object boxes cut out by GrabCut, and the warnings an answer carries."""
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from test_service import start_server

ROOT = Path(__file__).resolve().parents[1]
MP_PYTHON = os.environ.get("HOITG_MEDIAPIPE_PYTHON", str(ROOT / ".venv-mediapipe" / "bin" / "python"))


def astronaut():
    from skimage import data

    return data.astronaut()


@pytest.fixture(scope="module")
def person_model():
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.masks.person import PersonModel
    from hoitg.service.settings import default_export_dir

    b = Bundle.load(default_export_dir())
    files = b.manifest["person_model"]["files"]
    return PersonModel(b.root / files["detector"], b.root / files["landmarks"], threads=2)


def mediapipe_answer(tmp_path, photo="astronaut"):
    ok = Path(MP_PYTHON).is_file() and subprocess.run(
        [MP_PYTHON, "-c", "import mediapipe, skimage"], capture_output=True).returncode == 0
    if not ok:
        pytest.skip(f"mediapipe==0.10.14 is not installed at {MP_PYTHON} (scripts/test.sh makes .venv-mediapipe; "
                    "set HOITG_MEDIAPIPE_PYTHON to another one)")
    out = tmp_path / "mp.npz"
    r = subprocess.run([MP_PYTHON, str(ROOT / "tests" / "mediapipe_ref.py"), photo, str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    return np.load(out)


def test_ssd_anchor_layout():
    from hoitg.core.masks.person import ssd_anchors

    a = ssd_anchors()
    # 28x28 cells x 2 (stride 8) + 14x14 x 2 (16) + 7x7 x 6 (three stride-32 layers)
    assert a.shape == (28 * 28 * 2 + 14 * 14 * 2 + 7 * 7 * 6, 2) == (2254, 2)
    np.testing.assert_allclose(a[0], [0.5 / 28, 0.5 / 28])
    np.testing.assert_allclose(a[1], a[0])  # two anchors per cell
    np.testing.assert_allclose(a[2], [1.5 / 28, 0.5 / 28])
    np.testing.assert_allclose(a[1568], [0.5 / 14, 0.5 / 14])
    np.testing.assert_allclose(a[-1], [6.5 / 7, 6.5 / 7])


def test_region_turns_the_body_upright():
    """Keypoint 1 straight above keypoint 0 (an upright person): no rotation, side 2.5x the distance;
    lying to the right: a quarter turn."""
    from hoitg.core.masks.person import PersonModel

    r = PersonModel.region_from_keypoints(np.array([[0.5, 0.6], [0.5, 0.4]]), 200, 100)
    assert r.cx == pytest.approx(100) and r.cy == pytest.approx(60) and r.rotation == pytest.approx(0, abs=1e-6)
    assert r.w == pytest.approx(2 * 20 * 1.25, rel=1e-5) and r.h == r.w
    r = PersonModel.region_from_keypoints(np.array([[0.5, 0.5], [0.6, 0.5]]), 200, 100)
    assert r.rotation == pytest.approx(np.pi / 2, abs=1e-5) and r.w == pytest.approx(2 * 20 * 1.25, rel=1e-5)


def test_onnx_person_path_equals_mediapipe_on_the_astronaut(person_model, tmp_path):
    ref = mediapipe_answer(tmp_path)
    assert bool(ref["found"])
    ours = person_model.run(astronaut())
    assert ours is not None
    m, mref = ours.mask, ref["mask"] > 0.5
    assert (m & mref).sum() / (m | mref).sum() >= 0.98
    dev = np.linalg.norm(ours.landmarks_px[:, :2] - ref["landmarks"][:, :2], axis=1)
    visible = ref["landmarks"][:, 2] >= 0.9  # her face and shoulders (13 landmarks)
    assert visible.sum() >= 11
    assert dev[visible].max() <= 2.0, dev[visible]
    # landmarks MediaPipe itself barely sees (the elbow behind the helmet, the legs below the frame)
    # move with sub-pixel differences of the resampled detector input; they stay within a few px
    assert dev.mean() <= 3.5, dev
    np.testing.assert_allclose(ours.visibility[visible], ref["landmarks"][visible, 2], atol=0.02)


def test_no_person_in_noise(person_model):
    noise = (np.random.default_rng(0).random((480, 640, 3)) * 255).astype(np.uint8)
    assert person_model.run(noise) is None


def post(url, photo: np.ndarray, data, params=None):
    import httpx

    files = {"image": ("p.jpg", cv2.imencode(".jpg", cv2.cvtColor(photo, cv2.COLOR_RGB2BGR))[1].tobytes())}
    return httpx.post(url + "/v1/reconstruct", files=files, data=data, params=params, timeout=120)


def test_photo_only_request_on_a_real_photo(default_url):
    import base64

    import httpx

    ready = httpx.get(default_url + "/readyz").json()
    assert ready["person_model"]["kind"] == "mediapipe-blazepose" and ready["person_model"]["licence"] == "Apache-2.0"
    assert ready["segmenters"][0] == "person_model"
    r = post(default_url, astronaut(), {"object": "backpack"}, {"return_masks": "1"})
    assert r.status_code == 200, r.text
    a = r.json()
    assert a["masks"]["human"] == "person_model" and 0.5 < a["masks"]["confidence"]["human"] <= 1
    m = cv2.imdecode(np.frombuffer(base64.b64decode(a["masks"]["human_png"]), np.uint8), 0) > 127
    # by eye on the photo (512x512): her face and her suit are in, the backdrop is not
    assert m[90:150, 190:250].mean() > 0.98  # face
    assert m[300:420, 80:300].mean() > 0.95  # suit
    assert m[0:120, 0:50].mean() < 0.02 and m[0:180, 390:450].mean() < 0.02 and m[0:50, 300:370].mean() < 0.02
    assert len(a["person"]["landmarks_px"]) == 33 and a["person"]["landmark_names"][0] == "nose"
    nose = a["person"]["landmarks_px"][0]
    assert 200 < nose[0] < 245 and 110 < nose[1] < 150 and nose[2] > 0.9
    # the object came from the synthetic-trained U-Net: the answer says so
    if a["masks"]["object"] == "bundled_segmenter":
        assert any("trained on synthetic" in w for w in a["warnings"])


def test_the_pose_follows_her_landmarks_on_the_real_photo(default_url):
    """The astronaut: the network (trained on renders) gives a generic pose; fitted to the person
    model's landmarks, the answer's joints land on them (refine=all), and with refine=none the
    network's pose is returned and says so."""
    a = post(default_url, astronaut(), {"object": "backpack"}).json()
    from hoitg.service.schemas import Answer

    Answer.model_validate(a)  # a photo-only answer, with the person model's landmarks, keeps the schema
    stage = a["refine"]["pose_stage"]
    assert a["human"]["pose_source"] == "landmarks" and stage["accepted"], stage
    assert stage["landmark_error_px"]["network"] > 30  # the generic pose is far off (measured 70 px)
    # the bar, her upper body under 10 px: measured 7.4 px, fitted with her mask's outline too (which
    # it meets better: 25 -> 11 px); the landmarks alone 3.6 px with her shape (docs/SERVICE.md, "Pose")
    assert a["human"]["landmark_error_px"] < 10 and a["human"]["landmark_error_px"] < 0.3 * stage[
        "landmark_error_px"]["network"]
    sil = stage["terms"]["silhouette_px"]
    assert sil[1] < 0.6 * sil[0], sil  # and her outline
    # independently: project the answer's joints with its camera onto the person model's landmarks
    from hoitg.core.common.joints import BLAZEPOSE_NAMES, landmark_joint_pairs

    j = np.array(a["human"]["joints"])
    f, c = np.array(a["camera"]["focal_px"]), np.array(a["camera"]["principal_px"])
    uv = j[:, :2] / j[:, 2:3] * f + c
    lm = np.array(a["person"]["landmarks_px"])
    d = [np.linalg.norm(uv[jj] - lm[i, :2]) for i, jj in landmark_joint_pairs(BLAZEPOSE_NAMES)
         if lm[i, 2] >= 0.5 and 0 <= lm[i, 0] < 512 and 0 <= lm[i, 1] < 512]
    assert len(d) >= 8 and np.mean(d) < 10, d
    n = post(default_url, astronaut(), {"object": "backpack", "refine": "none"}).json()
    assert n["human"]["pose_source"] == "network" and "pose_stage" not in n["refine"]


def test_landmarks_of_someone_else_are_not_used(default_url):
    """Masks sent with the photo: the person model runs for landmarks only; landmarks that lie off
    the given person mask (another person, a wrong detection) are dropped, with a warning."""
    import httpx

    img = astronaut()
    h, w = img.shape[:2]
    elsewhere = np.zeros((h, w), np.uint8)
    elsewhere[380:500, 400:500] = 255  # a "person" in the corner: not her
    files = {"image": ("p.jpg", cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()),
             "human_mask": ("h.png", cv2.imencode(".png", elsewhere)[1].tobytes())}
    a = httpx.post(default_url + "/v1/reconstruct", files=files, data={"object": "backpack"}, timeout=120).json()
    assert "person" not in a and a["human"]["pose_source"] == "network"
    assert any("off the given human mask" in x for x in a["warnings"])
    # her own mask (the person model's, returned earlier): her landmarks are used
    first = post(default_url, img, {"object": "backpack", "refine": "none"}, {"return_masks": "1"}).json()
    import base64

    files["human_mask"] = ("h.png", base64.b64decode(first["masks"]["human_png"]))
    a = httpx.post(default_url + "/v1/reconstruct", files=files, data={"object": "backpack"}, timeout=120).json()
    assert "person" in a and a["human"]["pose_source"] == "landmarks"


def test_photo_without_a_person_is_refused(default_url):
    noise = (np.random.default_rng(1).random((480, 640, 3)) * 255).astype(np.uint8)
    r = post(default_url, noise, {"object": "backpack"})
    assert r.status_code == 422
    assert "no person found" in r.json()["detail"] and "human_mask" in r.json()["detail"]


def test_noise_photo_fails_in_batch_with_the_reason(tmp_path):
    from hoitg.service.settings import default_export_dir

    (tmp_path / "in").mkdir()
    noise = (np.random.default_rng(2).random((240, 320, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "in" / "noise.png"), noise)
    (tmp_path / "m.jsonl").write_text(json.dumps({"image": str(tmp_path / "in" / "noise.png"), "object": "stool"}))
    r = subprocess.run([sys.executable, "-m", "hoitg.cli", "batch", "--input", str(tmp_path / "m.jsonl"), "--out",
                        str(tmp_path / "out"), "--export", str(default_export_dir()), "--runtime", "ort"], capture_output=True, text=True)
    assert r.returncode == 1
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["failed"] == 1 and "no person found" in summary["failures"][0]["reason"]


def test_object_box_cuts_the_object_out_with_grabcut(tiny_data):
    """A box around the object (its true box, 10% margin) and the true person mask: GrabCut finds the
    object with IoU >= 0.8 on synthetic scenes."""
    from hoitg.model.data.dataset import SynthDataset
    from hoitg.model.training.segmenter import iou
    from hoitg.core.common.work_grid import mask_box
    from hoitg.core.masks.segment import grabcut_object

    ds = SynthDataset(tiny_data)
    ious = []
    for i in range(len(ds)):
        img, hm, om, _ = ds.load_raw(i)
        if om is None or om.sum() < 1500:
            continue
        x, y, w, h = mask_box(om)
        box = [x - 0.1 * w, y - 0.1 * h, 1.2 * w, 1.2 * h]
        got, how = grabcut_object(img, box, hm)
        assert how in ("grabcut", "box")
        ious.append(iou(got, om))
    assert len(ious) >= 3 and np.mean(ious) >= 0.8, ious


def test_a_box_grabcut_cannot_cut_is_the_box_less_the_person_and_says_so():
    """Where GrabCut finds no object (an object of the background's colours), the box less the person's
    pixels is the mask (all of the box where the person covers it): never nothing, never another rung."""
    from hoitg.core.prepare import prepare_inputs
    from hoitg.core.masks.segment import BOX_CONFIDENCE, MaskChain, grabcut_object

    img = np.full((200, 300, 3), 128, np.uint8)  # one colour: nothing to cut
    hm = np.zeros((200, 300), bool)
    hm[20:180, 40:120] = True
    mask, how = grabcut_object(img, [100, 50, 100, 100], hm)
    box = np.zeros_like(hm)
    box[50:150, 100:200] = True
    assert how == "box" and np.array_equal(mask, box & ~hm)
    mask, how = grabcut_object(img, [50, 50, 40, 40], hm)  # the person covers the box: the box itself
    assert how == "box" and mask.sum() == 1600
    ok, png = cv2.imencode(".png", img)
    _, masks, info, _ = prepare_inputs(png.tobytes(), cv2.imencode(".png", hm.astype(np.uint8) * 255)[1].tobytes(),
                                       None, None, None, "stool", 20.0, 12, MaskChain(), [100, 50, 100, 100])
    assert info["object"] == "object_box" and info["confidence"]["object"] == BOX_CONFIDENCE
    assert any("GrabCut found no object in object_box" in w for w in info["warnings"])


def test_object_box_in_a_request(default_url, tiny_data):
    """The service takes object_box: the object mask then comes from GrabCut in it."""
    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.model.data.dataset import SynthDataset
    from hoitg.model.training.segmenter import iou
    from hoitg.core.common.work_grid import mask_box
    import base64

    ds = SynthDataset(tiny_data)
    areas = [0 if ds.load_raw(k)[2] is None else int(ds.load_raw(k)[2].sum()) for k in range(len(ds))]
    img, hm, om, meta = ds.load_raw(int(np.argmax(areas)))
    x, y, w, h = mask_box(om)
    box = [x - 0.1 * w, y - 0.1 * h, 1.2 * w, 1.2 * h]
    files = {"image": ("p.png", cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()),
             "human_mask": ("h.png", cv2.imencode(".png", hm.astype(np.uint8) * 255)[1].tobytes())}
    import httpx

    name = load_catalog().names[int(meta["object_id"])]
    a = httpx.post(default_url + "/v1/reconstruct", files=files, params={"return_masks": "1"}, timeout=120,
                   data={"object": name, "object_box": json.dumps(box)}).json()
    from hoitg.core.masks.segment import GRABCUT_CONFIDENCE

    assert a["masks"]["object"] == "object_box" and a["masks"]["confidence"]["object"] == GRABCUT_CONFIDENCE
    got = cv2.imdecode(np.frombuffer(base64.b64decode(a["masks"]["object_png"]), np.uint8), 0) > 127
    assert iou(got, om) >= 0.7
    bad = httpx.post(default_url + "/v1/reconstruct", files=files, timeout=60,
                     data={"object": name, "object_box": "[10, 10, 0, 5]"})
    assert bad.status_code == 422 and "object_box" in bad.json()["detail"]


def test_warnings_for_tiny_and_distant_masks():
    from hoitg.core.masks.checks import mask_warnings

    shape = (400, 600, 3)
    hm = np.zeros(shape[:2], bool)
    hm[50:350, 50:150] = True
    om = np.zeros(shape[:2], bool)
    om[300:310, 500:510] = True  # 100 px, 0.04% of the photo, 350 px from the person
    w = mask_warnings([hm, om], ["given", "given"], [1.0, 1.0], shape)
    assert any("object mask is tiny" in s for s in w) and any("barely touch" in s for s in w)
    assert not any("human mask is tiny" in s for s in w)
    near = np.zeros(shape[:2], bool)
    near[200:300, 152:260] = True  # 2 px from the person
    assert mask_warnings([hm, near], ["given", "given"], [1.0, 1.0], shape) == []
    w = mask_warnings([hm, near], ["person_model", "bundled_segmenter"], [0.4, 0.8], shape)
    assert any("trained on synthetic renders" in s and "object" in s for s in w)
    assert any("unsure of the person" in s for s in w)
    w = mask_warnings([hm, None], ["given", "none"], [1.0, None], shape)
    assert any("no object mask" in s for s in w)


def test_unet_person_counts_only_when_sure(tiny_data):
    """Where the person model sees no one, the U-Net's person is used only above the bar (with a
    warning), and a photo-only noise image is still refused."""
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.model.data.dataset import SynthDataset
    from hoitg.core.common.errors import InputError
    from hoitg.core.prepare import prepare_inputs
    from hoitg.core.masks.segment import UNET_PERSON_FALLBACK, BundledSegmenter, MaskChain, PersonSegmenter
    from hoitg.service.settings import default_export_dir

    class SeesNoOne(PersonSegmenter):  # the real class's interface, a person model that finds nobody
        def __init__(self):
            pass

        def run(self, image):
            return None

    b = Bundle.load(default_export_dir())
    unet = BundledSegmenter(b.path("segmenter"), b.manifest["segmenter"], 2)
    chain = MaskChain([SeesNoOne(), unet])
    ds = SynthDataset(tiny_data)
    scenes = [ds.load_raw(k) for k in range(len(ds))]
    confs = [unet.run(img, int(gt["object_id"]))[1][0] or 0 for img, _, _, gt in scenes]
    img, hm, _, gt = scenes[int(np.argmax(confs))]
    assert max(confs) >= UNET_PERSON_FALLBACK, confs  # the U-Net is sure of at least one rendered person
    photo = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()
    name = b.catalog.names[int(gt["object_id"])]
    _, masks, info, _ = prepare_inputs(photo, None, None, None, None, name, object_id=int(gt["object_id"]),
                                       segmenter=chain)
    assert info["human"] == "bundled_segmenter" and "person model found no person" in info["warnings"][0]
    assert (masks[0] & hm).sum() / (masks[0] | hm).sum() > 0.5
    noise = cv2.imencode(".png", (np.random.default_rng(3).random((480, 640, 3)) * 255).astype(np.uint8))[1].tobytes()
    with pytest.raises(InputError, match="no person found"):
        prepare_inputs(noise, None, None, None, None, name, object_id=0, segmenter=chain)


def test_unet_masks_drop_specks_but_keep_split_objects():
    from hoitg.core.masks.segment import _main_parts

    m = np.zeros((100, 100), bool)
    m[20:60, 10:40] = True  # the object's left half (1200 px)
    m[20:60, 55:80] = True  # its right half, behind the person's arm (1000 px)
    m[90, 90] = m[5, 95] = True  # specks
    m[80:83, 10:13] = True
    out = _main_parts(m)
    assert out[20:60, 10:40].all() and out[20:60, 55:80].all()
    assert out.sum() == 1200 + 1000


def test_the_converter_rebuilds_the_shipped_person_model_exactly(tmp_path):
    """hoitg.model.export.tflite_onnx (one function per operator) converts MediaPipe's two TFLite files into the
    graphs the bundle ships: the same nodes in the same order, the same initialisers bit for bit."""
    import onnx
    from onnx import numpy_helper

    from hoitg.model.export.tflite_onnx import convert
    from hoitg.service.settings import default_export_dir

    r = subprocess.run([MP_PYTHON, "-c", "import mediapipe, os; print(os.path.dirname(mediapipe.__file__))"],
                       capture_output=True, text=True) if Path(MP_PYTHON).is_file() else None
    if r is None or r.returncode != 0:
        pytest.skip(f"mediapipe==0.10.14 is not installed at {MP_PYTHON} (scripts/test.sh makes .venv-mediapipe)")
    modules = Path(r.stdout.strip()) / "modules"
    shipped = default_export_dir() / "person"
    for module, name in (("pose_detection", "pose_detection"), ("pose_landmark", "pose_landmark_full")):
        info = convert(modules / module / f"{name}.tflite", tmp_path / f"{name}.onnx")
        got, want = onnx.load(str(tmp_path / f"{name}.onnx")), onnx.load(str(shipped / f"{name}.onnx"))
        assert [n.SerializeToString() for n in got.graph.node] == [n.SerializeToString() for n in want.graph.node]
        gi = {i.name: numpy_helper.to_array(i) for i in got.graph.initializer}
        wi = {i.name: numpy_helper.to_array(i) for i in want.graph.initializer}
        assert gi.keys() == wi.keys() and all(np.array_equal(gi[k], wi[k]) and gi[k].dtype == wi[k].dtype for k in gi)
        assert [o.SerializeToString() for o in got.graph.output] == [o.SerializeToString() for o in want.graph.output]
        assert info["ops"]["CONV_2D"] > 40 and "DEQUANTIZE" in info["ops"]


def _two_astronauts(person_model):
    """The astronaut beside her mirror image, and each one's person mask (the person model's own, on the
    single photo): two people in one photo."""
    a = astronaut()
    m = person_model.run(a).mask
    two = np.concatenate([a, a[:, ::-1]], 1).copy()
    z = np.zeros_like(m)
    return a, two, np.concatenate([m, z], 1), np.concatenate([z, m[:, ::-1]], 1)


def test_the_landmarks_are_the_masked_persons_where_two_people_are_in_the_photo(person_model):
    """Where the detector's most confident person is not the one the request's mask shows, the detection
    that overlaps the mask is used (before: no landmarks, and a warning)."""
    from hoitg.core.masks.checks import find_landmarks, landmarks_on_mask

    a, two, left, right = _two_astronauts(person_model)
    w = a.shape[1]
    top = person_model.run(two)
    on_right = top.box_xyxy[0] > w  # which of the two the detector prefers
    for mask, side in ((left, "left"), (right, "right")):
        got, warning = find_landmarks(person_model, two, mask)
        assert warning is None and got is not None, side
        x = float(np.median(got.landmarks_px[:, 0]))
        assert (x > w) == (side == "right"), (side, x)
        assert landmarks_on_mask(got, mask) >= 0.9
    assert on_right in (True, False)


def test_a_person_the_detector_cannot_see_gets_landmarks_from_the_masks_box(person_model):
    """The detector keys on the face: with the left astronaut's face painted over and the right one's kept,
    the detector sees only the right one; the left one's mask still gets landmarks (the landmark model on
    the mask's box), on her side and on her mask. (How
    well they fit: the real photo of a man seen from behind, docs/SERVICE.md.)"""
    from hoitg.core.masks.checks import LANDMARKS_ON_MASK, find_landmarks, landmarks_on_mask

    a, two, left, _ = _two_astronauts(person_model)
    x0, y0, x1, y1 = (int(v) for v in person_model.run(a).box_xyxy)  # the detection box: her face and hair
    two[y0:y1, x0:x1] = two[y0:y1, x0:x1].reshape(-1, 3).mean(0).astype(np.uint8)
    assert person_model.run(two).box_xyxy[0] > a.shape[1]  # only the right one is detected
    assert person_model.run(two, prefer_xyxy=[0, 0, a.shape[1], a.shape[0]]) is None  # none on the left
    got, warning = find_landmarks(person_model, two, left)
    assert warning is None and got is not None
    assert np.median(got.landmarks_px[:, 0]) < a.shape[1]
    assert landmarks_on_mask(got, left) >= LANDMARKS_ON_MASK
