"""What a request costs beside the network: masks decoded at once and beside the photo, warps over
the crop's part of the photo, the masks' nearness over their boxes' meeting; each against the plain
operation it stands for. (Large photos worked reduced: tests/test_work_scale.py.)"""
import cv2
import numpy as np
import pytest

import hoitg.core.decode.image as decode
from hoitg.core.common.work_grid import mask_boxes
from hoitg.core.crop.crop import _warp_mask, crop_warp
from hoitg.core.masks.checks import _within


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
