"""The network's 5-channel crop (numpy + OpenCV, no torch).

The reference's preprocessing: the interaction box (given, or the union of the two
masks' boxes) is made square about its centre and expanded 1.3x, then cropped and
warped to 512x512; the crop is RGB/255 and the masks binarised at 128.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from hoitg.core.bundle.bundle import PAPER_PREPROCESSING as DEFAULT
from hoitg.core.common.work_grid import mask_boxes
from hoitg.core.request.fields import validate_bbox



def union_box(boxes) -> np.ndarray:
    b = np.array(boxes, np.float64)
    x0, y0 = b[:, 0].min(), b[:, 1].min()
    x1, y1 = (b[:, 0] + b[:, 2]).max(), (b[:, 1] + b[:, 3]).max()
    return np.array([x0, y0, x1 - x0, y1 - y0])


def square_crop_box(bbox: np.ndarray, expansion: float = DEFAULT.box_expansion) -> np.ndarray:
    """[x, y, w, h] -> square [x0, y0, side] about its centre, expanded."""
    x, y, w, h = bbox
    cx, cy = x + w / 2, y + h / 2
    side = max(w, h) * expansion
    return np.array([cx - side / 2, cy - side / 2, side])


@dataclass
class Prepared:
    crop: np.ndarray  # [5, 512, 512] float32
    crop_box: np.ndarray  # [x0, y0, side] in the pixels of the photo as worked (``scale``)
    image_size: tuple  # (w, h)
    scale: object = None  # hoitg.core.decode.work_scale.WorkScale where the photo is worked reduced

    def intrinsics(self, focal_px256: float, input_px: int):
        x0, y0, side = self.crop_box
        f = focal_px256 * side / input_px
        return [f, f], [x0 + side / 2, y0 + side / 2]


def crop_warp(crop_box: np.ndarray, rotation_deg: float = 0.0, crop_px: int = DEFAULT.crop_px) -> np.ndarray:
    """The 2x3 affine map from image pixels to the ``crop_px`` crop of ``crop_box`` [x0, y0, side]
    (optionally rotated about the crop centre, for training augmentation)."""
    x0, y0, side = crop_box
    s = crop_px / side
    warp = np.array([[s, 0, -x0 * s], [0, s, -y0 * s]], np.float64)
    if rotation_deg:
        rot = cv2.getRotationMatrix2D((crop_px / 2, crop_px / 2), rotation_deg, 1.0)
        warp = rot @ np.vstack([warp, [0, 0, 1]])
    return warp


def warp_to_crop(image: np.ndarray, human_mask, object_mask, warp: np.ndarray,
                 crop_px: int = DEFAULT.crop_px, threshold: int = DEFAULT.mask_threshold) -> np.ndarray:
    """RGB uint8 image and bool masks (or None) of the same size -> [5, crop_px, crop_px] float32 (RGB/255, masks
    {0,1})."""
    rgb = cv2.warpAffine(image, warp, (crop_px, crop_px), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    out = np.empty((5, crop_px, crop_px), np.float32)
    for k in range(3):
        np.multiply(rgb[..., k], np.float32(1 / 255.0), out=out[k], casting="unsafe")
    for k, m in ((3, human_mask), (4, object_mask)):
        if m is None:
            out[k] = 0
        else:
            out[k] = _warp_mask(np.asarray(m, bool), warp, crop_px) >= threshold
    return out


def _warp_mask(mask: np.ndarray, warp: np.ndarray, crop_px: int = DEFAULT.crop_px) -> np.ndarray:
    """A bool photo-sized mask through ``warp`` to the crop, as uint8 0/255 (bilinear); only the
    part of the photo the crop sees is scaled to 0/255 and read."""
    inv = cv2.invertAffineTransform(warp)
    corners = np.array([[0, 0, 1], [crop_px, 0, 1], [0, crop_px, 1], [crop_px, crop_px, 1]], np.float64) @ inv.T
    h, w = mask.shape
    x0, y0 = (max(0, int(np.floor(v)) - 2) for v in corners.min(0))
    x1, y1 = min(w, int(np.ceil(corners[:, 0].max())) + 3), min(h, int(np.ceil(corners[:, 1].max())) + 3)
    if x1 <= x0 or y1 <= y0:
        return np.zeros((crop_px, crop_px), np.uint8)
    roi = mask[y0:y1, x0:x1].view(np.uint8) * np.uint8(255)
    shifted = warp.copy()
    shifted[:, 2] += warp[:, :2] @ np.array([x0, y0], np.float64)
    return cv2.warpAffine(roi, shifted, (crop_px, crop_px), flags=cv2.INTER_LINEAR)


def interaction_box(image_shape, human_mask, object_mask, bbox=None, boxes=None) -> np.ndarray:
    """The given bbox (validated), else the union of the masks' boxes, else the whole image."""
    h, w = image_shape[:2]
    if bbox is not None:
        return validate_bbox(bbox, image_shape)
    boxes = [b for b in (boxes or mask_boxes((human_mask, object_mask))) if b is not None]
    return union_box(boxes) if boxes else np.array([0, 0, w, h], np.float64)


def prepare(image: np.ndarray, human_mask: np.ndarray | None, object_mask: np.ndarray | None,
            bbox=None, shape=None, pre=None, boxes=None) -> Prepared:
    """RGB image and bool masks (or None), all of the photo's ``shape`` (h, w; a large photo's work scale: the
    caller's) -> the network input and the crop box. ``pre``: the bundle's preprocessing (``Bundle.preprocessing``;
    default: the reference's)."""

    pre = pre or DEFAULT
    h, w = shape[:2] if shape is not None else image.shape[:2]
    crop_box = square_crop_box(interaction_box((h, w), human_mask, object_mask, bbox, boxes), pre.box_expansion)
    warp = crop_warp(crop_box, crop_px=pre.crop_px)
    crop = warp_to_crop(image, human_mask, object_mask, warp, pre.crop_px, pre.mask_threshold)
    return Prepared(crop, crop_box, (w, h))
