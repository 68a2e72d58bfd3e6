"""What a request costs beside the network: masks decoded at once and beside the photo, warps over
the crop's part of the photo, and (optional, ``HOITG_REDUCED_DECODE``) the photo decoded only as
finely as the crop needs (JPEG DCT-domain reduction). The default path's answers do not move;
the reduced one's move by a few mm (an averaged crop instead of a bilinear sample): measured and
bounded here, documented in docs/SERVICE.md ("Cost")."""
import cv2
import numpy as np
import pytest

import hoitg.core.decode.image as decode
from hoitg.core.common.work_grid import mask_boxes
from hoitg.core.crop.crop import _warp_mask, crop_warp
from hoitg.core.masks.checks import _within
from hoitg.core.prepare import prepare_inputs
from hoitg.core.bundle.bundle import Bundle
from hoitg.model.data.dataset import SynthDataset
from hoitg.core.answer.results import build_result
from hoitg.core.runtime.runtime import Runtime
from hoitg.service.settings import default_export_dir


def _answer(rt, bundle, jpg, hm, om, oid, reduced=False):
    prep, masks, info, _ = prepare_inputs(jpg, hm, om, None, None, bundle.catalog.names[oid], 40, oid,
                                          reduced_decode=reduced)
    out = rt.run(prep.crop[None], np.array([oid]))
    res = build_result(bundle, prep, {k: v[0] for k, v in out.items()}, oid, info)
    return res, info


def test_reduced_decoding_moves_the_answers_by_millimetres(tiny_data, monkeypatch):
    monkeypatch.setattr(decode, "REDUCTION_MARGIN", 1.0)  # the crop's 512 px and no more: the reduction runs often
    bundle = Bundle.load(default_export_dir())
    rt = Runtime(bundle, 2)
    ds = SynthDataset(tiny_data)
    reduced = 0
    for i in range(min(4, len(ds))):
        img, hm, om, gt = ds.load_raw(i)
        k = 5  # a 3200x2400 photo: its crop is over 1024 px, so the JPEG decodes at 1/2 or less
        big = cv2.resize(img, None, fx=k, fy=k, interpolation=cv2.INTER_CUBIC)
        jpg = cv2.imencode(".jpg", cv2.cvtColor(big, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
        png = lambda m: cv2.imencode(".png", cv2.resize(m.astype(np.uint8) * 255, None, fx=k, fy=k,  # noqa: E731
                                                        interpolation=cv2.INTER_NEAREST))[1].tobytes()
        oid = int(gt["object_id"])
        fast, info = _answer(rt, bundle, jpg, png(hm), png(om), oid, reduced=True)
        full, info_full = _answer(rt, bundle, jpg, png(hm), png(om), oid)
        assert info_full["decoded_at"] == "1/1"
        reduced += info["decoded_at"] != "1/1"
        dv = np.linalg.norm(fast.human_vertices - full.human_vertices, axis=1).mean()
        do = np.linalg.norm(fast.object_vertices - full.object_vertices, axis=1).mean()
        r1, r2 = np.asarray(fast.rotation), np.asarray(full.rotation)
        angle = np.degrees(np.arccos(np.clip((np.trace(r1.T @ r2) - 1) / 2, -1, 1)))
        # measured: 1.7-7.3 mm and 0.04-0.13 degrees at 1/2-1/4
        assert dv < 0.015 and do < 0.015 and angle < 0.5, (info["decoded_at"], dv, do, angle)
    assert reduced >= 2  # the reduced path ran


def test_brightest_channel_and_mask_warp_match_the_plain_ones():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (50, 70, 3), dtype=np.uint8)
    assert np.array_equal(decode.brightest_channel(img), img.max(-1))
    assert np.array_equal(decode.brightest_channel(img.astype(np.uint16) * 257), img.max(-1))
    for t in range(40):
        h, w = rng.integers(100, 700, 2)
        m = np.zeros((h, w), bool)
        m[rng.integers(0, h // 2):rng.integers(h // 2, h), rng.integers(0, w // 2):rng.integers(w // 2, w)] = True
        warp = crop_warp(np.array([rng.uniform(-100, w), rng.uniform(-100, h), rng.uniform(20, 1500)]),
                             rotation_deg=float(rng.uniform(-20, 20)))
        ref = cv2.warpAffine(m.astype(np.uint8) * 255, warp, (512, 512), flags=cv2.INTER_LINEAR) >= 128
        # fixed-point interpolation may round one boundary pixel the other way
        assert ((_warp_mask(m, warp) >= 128) != ref).sum() <= 2


@pytest.mark.parametrize("d", [3, 10])
def test_within_equals_a_dilation(d):
    rng = np.random.default_rng(d)
    for _ in range(200):
        h, w = rng.integers(20, 120, 2)
        a, b = np.zeros((h, w), bool), np.zeros((h, w), bool)
        for m in (a, b):
            y, x = rng.integers(0, h), rng.integers(0, w)
            m[y:y + rng.integers(1, 20), x:x + rng.integers(1, 20)] = True
        full = (cv2.dilate(a.astype(np.uint8), np.ones((2 * d + 1, 2 * d + 1), np.uint8)).astype(bool) & b).any()
        assert full == _within(a, b, d, mask_boxes((a, b)))
