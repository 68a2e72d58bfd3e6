"""The refinement stage: known poses recovered from rendered masks, occlusion that must not pull,
``refine=none`` leaving the network's answer as it is, and bad keypoints refused."""
import json

import numpy as np
import pytest

from hoitg.core.fit.refine import fit_human, fit_object
from hoitg.core.common.work_grid import View, masked_iou, rotation_from_vector, silhouette

W, H = 640, 480
FOCAL = 600.0


def rotation_deg(r1, r2):
    return float(np.degrees(np.arccos(np.clip((np.trace(r1.T @ r2) - 1) / 2, -1, 1))))


def photo_view():
    """The work grid (192 px, as the service's) over the photo's 480x480 centre."""
    return View.from_answer([80, 0, 480], [FOCAL, FOCAL], [W / 2, H / 2])


@pytest.fixture(scope="module")
def box():
    from hoitg.core.bundle.catalog import load_catalog

    return load_catalog()["suitcase"]  # a box of three different sides: its rotation shows in the silhouette


def test_a_moved_and_turned_object_is_brought_back(box):
    view = photo_view()
    r_true = rotation_from_vector(np.array([0.3, 0.8, -0.2]))
    t_true = np.array([0.05, 0.1, 2.2])
    mask = silhouette(box.vertices @ r_true.T + t_true, box.faces, view)
    assert mask.sum() > 1500
    valid = np.ones_like(mask)
    # within what the service lets the fit change (10 degrees a rotation component, 25 cm sideways;
    # the depth stays: docs/SERVICE.md, "Refinement")
    for axis, deg, dt in ((np.array([0, 0, 1.0]), 8, [0.06, -0.04, 0.0]), (np.array([1, 0.5, 0]), 8, [-0.05, 0.05, 0.0])):
        r0 = rotation_from_vector(np.radians(deg) * axis / np.linalg.norm(axis)) @ r_true
        t0 = t_true + dt
        r, t = fit_object(r0, t0, box.vertices, box.faces, mask, None, valid, view)
        assert rotation_deg(r, r_true) < 3.0, rotation_deg(r, r_true)
        assert np.linalg.norm(t - t_true) < 0.025, (t - t_true)
        assert np.linalg.norm(t - t_true) < 0.4 * np.linalg.norm(dt)
        fitted = silhouette(box.vertices @ r.T + t, box.faces, view)
        start = silhouette(box.vertices @ r0.T + t0, box.faces, view)
        assert masked_iou(fitted, mask, None, valid) > max(0.85, masked_iou(start, mask, None, valid))


def test_occlusion_by_the_person_does_not_pull_the_object(box):
    """The person covers the left half of the object: the visible mask is only the right half. From
    the true pose the fit stays; without the occluder it would shrink the object into that half."""
    view = photo_view()
    r_true = rotation_from_vector(np.array([0.2, 1.2, 0.1]))
    t_true = np.array([0.0, 0.05, 2.0])
    full = silhouette(box.vertices @ r_true.T + t_true, box.faces, view)
    xs = np.nonzero(full.any(0))[0]
    person = np.zeros_like(full)
    person[:, : (xs.min() + xs.max()) // 2] = True
    visible = full & ~person
    valid = np.ones_like(full)
    r, t = fit_object(r_true, t_true, box.vertices, box.faces, visible, person, valid, view)
    assert rotation_deg(r, r_true) < 2.0 and np.linalg.norm(t - t_true) < 0.025
    r_b, t_b = fit_object(r_true, t_true, box.vertices, box.faces, visible, None, valid, view)
    assert np.linalg.norm(t_b - t_true) > 3 * max(np.linalg.norm(t - t_true), 0.005)  # what occlusion-awareness prevents


def test_the_human_translation_is_recovered(anny):
    import torch

    from hoitg.core.common.joints import JOINT_NAMES

    view = photo_view()
    with torch.no_grad():
        out = anny(torch.zeros(1, 10), torch.zeros(1, 52, 3))
    v = out["vertices"][0].double().numpy() + [0.0, 0.1, 3.0]
    j = out["joints"][0].double().numpy() + [0.0, 0.1, 3.0]
    faces = anny.faces.numpy()
    mask = silhouette(v, faces, view)
    valid = np.ones_like(mask)
    off = np.array([0.06, -0.04, 0.25])
    d, _ = fit_human(v + off, faces, j + off, mask, None, valid, view)
    assert np.linalg.norm((d + off)[:2]) < 0.015 and abs((d + off)[2]) < 0.06, d + off
    # with landmarks too (the true joints' projections), the same answer
    pairs = [JOINT_NAMES.index(n) for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip", "nose",
                                             "left_knee", "right_knee")]
    uv = view.project(j[pairs])
    lm = [(k, x, y, 1.0) for k, (x, y) in zip(pairs, uv)]
    d2, _ = fit_human(v + off, faces, j + off, mask, None, valid, view, lm)
    assert np.linalg.norm((d2 + off)[:2]) < 0.015 and abs((d2 + off)[2]) < 0.06, d2 + off


def test_refine_none_is_the_networks_answer(lite_bundle, tiny_data):
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.model.data.dataset import SynthDataset
    from hoitg.service.batch import LocalRunner, Row
    from hoitg.core.crop.crop import prepare
    from hoitg.core.answer.results import build_result
    from hoitg.core.runtime.runtime import Runtime
    import cv2

    img, hm, om, gt = SynthDataset(tiny_data).load_raw(0)
    path = tiny_data / "samples" / "000000"
    row = Row("s", str(path) + ".jpg", "backpack", str(path) + "_human.png", str(path) + "_object.png")
    answers = {}
    for mode in ("none", "all"):
        (_, a, _, err, _), = LocalRunner(lite_bundle[0], 1, 1, refine=mode).run([row])
        assert err is None
        answers[mode] = a
    b = Bundle.load(lite_bundle[0])
    photo = cv2.cvtColor(cv2.imread(str(path) + ".jpg"), cv2.COLOR_BGR2RGB)
    prep = prepare(photo, hm, om)
    out = Runtime(b, 1).run(prep.crop[None], np.array([b.catalog.index("backpack")]))
    bare = build_result(b, prep, {k: v[0] for k, v in out.items()}, b.catalog.index("backpack"), {}).to_answer()
    n = answers["none"]
    assert n["object"]["rotation"] == bare["object"]["rotation"] and n["object"]["translation"] == bare["object"]["translation"]
    assert n["human"]["joints"] == bare["human"]["joints"] and n["human"]["refine_translation_m"] == [0, 0, 0]
    assert n["refine"] == {"mode": "none", "human": False, "object": False, "pose": False, "clothes": False}
    assert n["human"]["pose_source"] == "network"
    a = answers["all"]
    assert a["object"]["network"]["rotation"] == bare["object"]["rotation"]
    # what "all" keeps, it keeps because the agreement rose
    if a["refine"]["object"]:
        assert a["agreement"]["object_mask_iou"] > a["agreement_network"]["object_mask_iou"]


@pytest.mark.parametrize("kps, message", [
    ([[10, 10, 1.0]] * 16, "17 \\(COCO\\) or 33"),
    ([[10, 10, 1.0]] * 16 + [[float("nan"), 10, 1.0]], "non-finite"),
    ([[10, 10, 1.0]] * 16 + [[5000, 10, 0.9]], "outside the 640x480 photo"),
    ([[10, 10, 1.0]] * 16 + [[10, 10, 1.5]], "outside 0..1"),
    ("[[1, 2]", "JSON"),
])
def test_bad_keypoints_are_refused(kps, message):
    from hoitg.core.request.fields import parse_keypoints

    with pytest.raises(ValueError, match=message):
        parse_keypoints(kps if isinstance(kps, str) else json.dumps(kps).replace("NaN", "NaN"), (480, 640))


def test_bad_keypoints_and_refine_get_422(lite_bundle):
    import cv2
    import httpx

    from test_service import start_server

    proc, url = start_server(lite_bundle[0])
    try:
        img = (np.random.default_rng(0).random((480, 640, 3)) * 255).astype(np.uint8)
        files = {"image": ("p.png", cv2.imencode(".png", img)[1].tobytes())}
        r = httpx.post(url + "/v1/reconstruct", files=files, data={"object": "stool", "keypoints": "[[1, 2, 0.5]]"},
                       timeout=60)
        assert r.status_code == 422 and "17 (COCO) or 33" in r.json()["detail"]
        r = httpx.post(url + "/v1/reconstruct", files=files, data={"object": "stool"}, params={"refine": "most"},
                       timeout=60)
        assert r.status_code == 422 and "refine" in r.json()["detail"]
        assert "'none', 'object', 'human', 'pose', 'all' or 'thorough'" in r.json()["detail"]
        ok = httpx.post(url + "/v1/reconstruct", files=files, timeout=60,
                        data={"object": "stool", "keypoints": json.dumps([[320, 200, 0.9]] * 17)}).json()
        assert ok["refine"]["mode"] == "all" and "refine" in ok["timings_ms"]
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.parametrize("focal", ["32", "100", "647"])
def test_full_frame_masks_with_short_focal_lengths_never_fail(lite_bundle, focal):
    """Masks that fill the frame with a real camera of a short focal length (the hardening issue's 500s):
    the answer comes back, refined or, where a fit cannot run, the network's with a warning."""
    import cv2

    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.reconstructor import Reconstructor
    from hoitg.core.request.request import Request

    rng = np.random.default_rng(3)
    photo = cv2.imencode(".jpg", rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))[1].tobytes()
    hm = np.zeros((480, 640), np.uint8)
    hm[:, :400] = 255
    om = np.zeros((480, 640), np.uint8)
    om[:, 400:] = 255
    rec = Reconstructor.open(Bundle.load(lite_bundle[0]), threads=1)
    res = rec(Request(image=photo, object="chairblack", human_mask=cv2.imencode(".png", hm)[1].tobytes(),
                      object_mask=cv2.imencode(".png", om)[1].tobytes(), camera={"focal_px": focal}))
    a = res.to_answer()
    assert a["camera"]["focal_px"] == [float(focal)] * 2
    assert np.isfinite(np.asarray(a["object"]["translation"])).all()
    if "error" in a["refine"]:
        assert any("refinement failed" in w for w in a["warnings"])


def test_a_failing_fit_answers_with_the_networks_pose_and_a_warning(lite_bundle, tiny_data, monkeypatch):
    from hoitg.core.fit import object_search
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.reconstructor import Reconstructor
    from hoitg.core.request.request import Request

    def broken(*a, **k):
        raise FloatingPointError("made to fail")

    monkeypatch.setattr(object_search, "search_object", broken)
    path = tiny_data / "samples" / "000000"
    req = Request(image=(path.parent / "000000.jpg").read_bytes(), object="backpack",
                  human_mask=(path.parent / "000000_human.png").read_bytes(),
                  object_mask=(path.parent / "000000_object.png").read_bytes(), refine="object")
    rec = Reconstructor.open(Bundle.load(lite_bundle[0]), threads=1)
    res = rec(req)
    a = res.to_answer()
    assert a["refine"]["error"] == "FloatingPointError: made to fail"
    assert a["object"]["rotation"] == a["object"]["network"]["rotation"]
    assert any("refinement failed" in w for w in a["warnings"])
    # and with the fit working again, the same request is refined
    monkeypatch.undo()
    assert "error" not in rec(req).refine


@pytest.mark.parametrize("var, value, message", [
    ("HOITG_REFINE", "bogus", "refine must be one of none|object|human|pose|all|thorough, not 'bogus'"),
    ("HOITG_RUNTIME", "tpu", "runtime must be one of auto|ort|openvino|openvino-mixed|openvino-bf16|cuda, not 'tpu'"),
    ("HOITG_LOG_FORMAT", "xml", "log_format must be text or json, not 'xml'")])
def test_a_bad_setting_stops_the_server_at_start(var, value, message):
    import os
    import subprocess
    import sys

    env = dict(os.environ, **{var: value})
    r = subprocess.run([sys.executable, "-m", "hoitg.cli", "serve"], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2
    assert message in r.stderr


def test_the_reconstructor_owns_its_decoding_threads(lite_bundle, tiny_data):
    """The photo and a mask decode on the Reconstructor's own pool (not a module's); close() lets it go."""
    import cv2

    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.reconstructor import Reconstructor
    from hoitg.core.request.request import Request
    from hoitg.model.data.dataset import SynthDataset

    img, hm, om, gt = SynthDataset(tiny_data).load_raw(0)
    enc = lambda a, ext: cv2.imencode(ext, a)[1].tobytes()  # noqa: E731
    rec = Reconstructor.open(Bundle.load(lite_bundle[0]), threads=1, refine="none")
    req = Request(enc(img[..., ::-1], ".jpg"), str(int(gt["object_id"])), enc(hm.astype(np.uint8) * 255, ".png"),
                  enc(om.astype(np.uint8) * 255, ".png"))
    rec.prepare(req)
    ours = {t.name for t in rec.pool._threads}
    assert ours and all(n.startswith("hoitg-decode") for n in ours)
    rec.close()
    with pytest.raises(RuntimeError):
        rec.prepare(req)


def test_the_fits_run_numpys_and_scipys_blas_on_one_thread_unless_told_otherwise():
    """Importing the fits limits both OpenBLAS libraries (numpy's and scipy's own) to one thread, or to
    HOITG_BLAS_THREADS; a value that is not a thread count is refused with a message naming the variable."""
    import os
    import subprocess
    import sys

    code = ("import hoitg.core.fit, threadpoolctl; "
            "print(sorted({i['num_threads'] for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas'}), "
            "len([i for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas']))")

    def run(value):
        env = {k: v for k, v in os.environ.items() if k != "HOITG_BLAS_THREADS"}
        if value is not None:
            env["HOITG_BLAS_THREADS"] = value
        return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)

    default, two, bad = run(None), run("2"), run("many")
    assert default.stdout.split() == ["[1]", "2"], default.stdout + default.stderr  # both libraries, one thread
    assert two.stdout.split()[0] == "[2]", two.stdout + two.stderr
    assert bad.returncode != 0 and "HOITG_BLAS_THREADS must be a whole number of threads" in bad.stderr
