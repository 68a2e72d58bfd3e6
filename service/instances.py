"""Detectron2/COCO-style instance predictions -> a human mask and an object mask.

Accepted: a JSON list (or ``{"instances": [...]}``) of
``{"label" or "category_id", "score", "bbox": [x, y, w, h], "segmentation": ...}``
where the segmentation is COCO RLE (``{"size": [h, w], "counts": [...] or "<string>"}``)
or polygons (``[[x0, y0, x1, y1, ...], ...]``, vertices at pixel centres, boundary
pixels included: the rectangle through (100, 50) and (199, 119) covers
``mask[50:120, 100:200]``).

The picking rule (docs/SERVICE.md):
- person: instances labelled "person" (or ``category_id`` 0, Detectron2's contiguous
  COCO id, when there is no label); the highest score wins;
- object: among the other instances, the one with the highest
  ``2 * (label == requested object) + 1 * (its box overlaps the person's) + score``.
Instances with a score below 0.05 are ignored.
"""
from __future__ import annotations

import json

import cv2
import numpy as np

from hoitg.service.preprocess import InputError

MIN_SCORE = 0.05


def rle_counts_from_string(s: str) -> list[int]:
    """Decode COCO's compressed RLE string (5 bits a character, differential after 2)."""
    counts, p = [], 0
    while p < len(s):
        x, k, more = 0, 0, True
        while more:
            c = ord(s[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def rle_counts_to_string(counts: list[int]) -> str:
    """Encode counts as COCO's compressed RLE string (the inverse of the above)."""
    out = []
    for i, x in enumerate(counts):
        if i > 2:
            x -= counts[i - 2]
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def rle_decode(rle: dict) -> np.ndarray:
    """COCO RLE (column-major runs, starting with background) -> bool [h, w]."""
    try:
        h, w = (int(v) for v in rle["size"])
        counts = rle["counts"]
    except (KeyError, TypeError, ValueError):
        raise InputError(422, "an RLE segmentation needs 'size': [h, w] and 'counts'")
    if isinstance(counts, (bytes, str)):
        counts = rle_counts_from_string(counts.decode() if isinstance(counts, bytes) else counts)
    counts = np.asarray(counts, dtype=np.int64)
    if (counts < 0).any() or counts.sum() != h * w:
        raise InputError(422, f"RLE counts add up to {int(counts.sum())}, not h*w = {h * w}")
    vals = np.zeros(len(counts), bool)
    vals[1::2] = True
    flat = np.repeat(vals, counts)
    return flat.reshape(w, h).T


def rle_encode(mask: np.ndarray) -> dict:
    """bool [h, w] -> uncompressed COCO RLE (for tests and clients)."""
    flat = np.asarray(mask, bool).T.reshape(-1)
    change = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        counts = [0] + counts
    return {"size": list(mask.shape[:2]), "counts": counts}


def polygons_to_mask(polys, shape) -> np.ndarray:
    mask = np.zeros(shape[:2], np.uint8)
    try:
        pts = [np.asarray(p, np.float64).reshape(-1, 2) for p in polys]
    except (TypeError, ValueError):
        raise InputError(422, "polygon segmentations must be lists of [x0, y0, x1, y1, ...]")
    for p in pts:
        if len(p) < 3:
            raise InputError(422, "a polygon needs at least 3 points")
        # vertices are pixel centres (x, y); the boundary pixels are inside (OpenCV's fillPoly)
        cv2.fillPoly(mask, [np.round(p).astype(np.int32)], 1)
    return mask.astype(bool)


def parse_instances(text: str) -> list[dict]:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(422, f"instances is not valid JSON ({e.msg} at position {e.pos})")
    if isinstance(data, dict):
        data = data.get("instances")
    if not isinstance(data, list):
        raise InputError(422, "instances must be a JSON list of {label|category_id, score, bbox, segmentation}")
    for i, inst in enumerate(data):
        if not isinstance(inst, dict) or ("label" not in inst and "category_id" not in inst):
            raise InputError(422, f"instance {i} needs a 'label' or a 'category_id'")
        if "segmentation" not in inst:
            raise InputError(422, f"instance {i} has no 'segmentation'")
    return data


def instance_mask(inst: dict, shape) -> np.ndarray:
    if "mask" in inst:  # already decoded (an external segmenter's instances)
        return np.asarray(inst["mask"], bool)
    seg = inst["segmentation"]
    if isinstance(seg, dict):
        m = rle_decode(seg)
        if m.shape != tuple(shape[:2]):
            raise InputError(422, f"an RLE mask is {m.shape[1]}x{m.shape[0]} but the image is {shape[1]}x{shape[0]}")
        return m
    if isinstance(seg, list):
        return polygons_to_mask(seg, shape)
    raise InputError(422, "segmentation must be an RLE dict or a list of polygons")


def _is_person(inst) -> bool:
    if "label" in inst:
        return str(inst["label"]).strip().lower() == "person"
    return int(inst["category_id"]) == 0


def _box(inst, mask):
    if "bbox" in inst and len(inst["bbox"]) == 4:
        return np.asarray(inst["bbox"], np.float64)
    ys, xs = np.nonzero(mask)
    return np.array([xs.min(), ys.min(), xs.ptp() + 1, ys.ptp() + 1], np.float64) if len(xs) else np.zeros(4)


def _overlap(a, b) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


def pick_masks(instances: list[dict], object_name: str, shape):
    """-> (human_mask or None, object_mask or None), by the documented rule."""
    insts = [i for i in instances if float(i.get("score", 1.0)) >= MIN_SCORE]
    people = sorted((i for i in insts if _is_person(i)), key=lambda i: -float(i.get("score", 1.0)))
    human = instance_mask(people[0], shape) if people else None
    hbox = _box(people[0], human) if people else None
    best, best_key = None, None
    for inst in insts:
        if _is_person(inst):
            continue
        m = instance_mask(inst, shape)
        match = str(inst.get("label", "")).strip().lower() == object_name.lower()
        over = hbox is not None and _overlap(_box(inst, m), hbox)
        key = 2 * match + 1 * over + float(inst.get("score", 1.0))
        if best_key is None or key > best_key:
            best, best_key = m, key
    if human is not None and not human.any():
        human = None
    if best is not None and not best.any():
        best = None
    return human, best
