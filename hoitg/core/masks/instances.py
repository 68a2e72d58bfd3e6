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
import math

import cv2
import numpy as np

from hoitg.core.common.errors import InputError
from hoitg.core.common.work_grid import mask_box

MIN_SCORE = 0.05


def rle_counts_from_string(s: str, total: int | None = None) -> list[int]:
    """Decode COCO's compressed RLE string (5 bits a character, differential after 2).

    With ``total`` (h*w) every count is checked as it is decoded: characters outside COCO's
    alphabet ('0'..'o'), a string cut inside a number, more than 13 characters to one number
    (65 bits), or a count outside 0..total are refused (InputError 422), before any work
    grows with the numbers' size."""
    counts, p, n = [], 0, len(s)
    while p < n:
        x, k, more = 0, 0, True
        while more:
            if p >= n:
                raise InputError(422, "an RLE counts string ends inside a number: it is truncated")
            c = ord(s[p]) - 48
            if not 0 <= c < 64:
                raise InputError(422, f"an RLE counts string has {s[p]!r} at position {p}; COCO's strings use "
                                      "the characters '0' to 'o'")
            if k >= 13:
                raise InputError(422, "an RLE counts string holds a number of more than 64 bits")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        if total is not None and not 0 <= x <= total:
            raise InputError(422, f"an RLE count ({x}) is outside 0..h*w = {total}")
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


def _exact_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def finite_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def rle_counts(rle, shape=None) -> tuple[int, int, np.ndarray]:
    """Validate a COCO RLE -> (h, w, counts int64). ``size`` must be two integers (the
    photo's [h, w] when ``shape`` is given: checked before anything is allocated), the counts
    non-negative integers whose exact sum is h*w."""
    if not isinstance(rle, dict) or "size" not in rle or "counts" not in rle:
        raise InputError(422, "an RLE segmentation needs 'size': [h, w] and 'counts'")
    size = rle["size"]
    if not (isinstance(size, list) and len(size) == 2 and all(_exact_int(v) and 0 < v <= 1 << 20 for v in size)):
        raise InputError(422, f"an RLE 'size' must be two positive integers [h, w], got {str(size)[:60]}")
    h, w = size
    if shape is not None and (h, w) != tuple(shape[:2]):
        raise InputError(422, f"an RLE mask is {w}x{h} but the image is {shape[1]}x{shape[0]}: RLE 'size' is "
                              "[h, w] of the photo")
    total = h * w
    raw = rle["counts"]
    if isinstance(raw, bytes):
        try:
            raw = raw.decode("ascii")
        except UnicodeDecodeError:
            raise InputError(422, "an RLE counts string must be ASCII")
    if isinstance(raw, str):
        if len(raw) > 13 * (total + 1):
            raise InputError(422, "an RLE counts string is longer than any mask of its size needs")
        counts = rle_counts_from_string(raw, total)
    elif isinstance(raw, list):
        if len(raw) > total + 1:
            raise InputError(422, f"an RLE has {len(raw)} counts; a {w}x{h} mask has at most {total + 1}")
        if not all(_exact_int(c) and 0 <= c <= total for c in raw):
            raise InputError(422, f"RLE counts must be integers in 0..h*w = {total}")
        counts = raw
    else:
        raise InputError(422, "RLE 'counts' must be a list of integers or COCO's compressed string")
    s = sum(counts)  # Python integers: no wrap-around
    if s != total:
        raise InputError(422, f"RLE counts add up to {s}, not h*w = {total}")
    return h, w, np.asarray(counts, dtype=np.int64)


def rle_decode(rle: dict, shape=None) -> np.ndarray:
    """COCO RLE (column-major runs, starting with background) -> bool [h, w]."""
    h, w, counts = rle_counts(rle, shape)
    vals = np.zeros(len(counts), bool)
    vals[1::2] = True
    flat = np.repeat(vals, counts)
    return flat.reshape(w, h).T


def rle_box(rle: dict, shape=None) -> np.ndarray:
    """[x, y, w, h] of an RLE's foreground, from its runs alone (no mask is made)."""
    h, w, counts = rle_counts(rle, shape)
    ends = np.cumsum(counts)
    starts = ends - counts
    fg = (np.arange(len(counts)) % 2 == 1) & (counts > 0)
    if not fg.any():
        return np.zeros(4)
    s, e = starts[fg], ends[fg] - 1
    cx0, cx1 = s // h, e // h
    x0, x1 = int(cx0.min()), int(cx1.max())
    multi = cx1 > cx0  # a run over a column's end covers every row
    y0 = 0 if multi.any() else int((s % h).min())
    y1 = h - 1 if multi.any() else int((e % h).max())
    return np.array([x0, y0, x1 - x0 + 1, y1 - y0 + 1], np.float64)


def rle_encode(mask: np.ndarray) -> dict:
    """bool [h, w] -> uncompressed COCO RLE (for tests and clients)."""
    flat = np.asarray(mask, bool).T.reshape(-1)
    change = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        counts = [0] + counts
    return {"size": list(mask.shape[:2]), "counts": counts}


MAX_POLYGON_POINTS = 100_000  # per instance
MAX_INSTANCES = 256
MAX_JSON_DEPTH = 8  # {"instances": [ {"segmentation": [[x, y, ...]]} ]} is 5 deep


def polygon_points(polys, shape) -> list[np.ndarray]:
    """Validate polygons -> [n, 2] float arrays. Coordinates must be finite numbers within one
    photo's size outside the photo; at most MAX_POLYGON_POINTS points."""
    h, w = shape[:2]
    if not isinstance(polys, list) or not polys:
        raise InputError(422, "polygon segmentations must be a non-empty list of [x0, y0, x1, y1, ...]")
    out, n = [], 0
    for p in polys:
        if not isinstance(p, list) or len(p) % 2 or len(p) < 6:
            raise InputError(422, "each polygon must be a flat list [x0, y0, x1, y1, ...] of at least 3 points")
        n += len(p) // 2
        if n > MAX_POLYGON_POINTS:
            raise InputError(422, f"polygons have more than {MAX_POLYGON_POINTS} points")
        if not all(finite_number(v) for v in p):
            raise InputError(422, "polygon coordinates must be finite numbers")
        a = np.asarray(p, np.float64).reshape(-1, 2)
        if (a[:, 0] < -w).any() or (a[:, 0] > 2 * w).any() or (a[:, 1] < -h).any() or (a[:, 1] > 2 * h).any():
            raise InputError(422, f"polygon coordinates lie more than the photo's size outside the {w}x{h} photo")
        out.append(a)
    return out


def polygons_to_mask(polys, shape) -> np.ndarray:
    mask = np.zeros(shape[:2], np.uint8)
    for p in polygon_points(polys, shape):
        # vertices are pixel centres (x, y); the boundary pixels are inside (OpenCV's fillPoly)
        cv2.fillPoly(mask, [np.round(p).astype(np.int32)], 1)
    return mask.astype(bool)


def polygon_box(polys, shape) -> np.ndarray:
    pts = np.concatenate(polygon_points(polys, shape))
    h, w = shape[:2]
    x0, y0 = np.clip(np.round(pts.min(0)), 0, [w - 1, h - 1])
    x1, y1 = np.clip(np.round(pts.max(0)), 0, [w - 1, h - 1])
    return np.array([x0, y0, x1 - x0 + 1, y1 - y0 + 1], np.float64)


def json_depth(text: str) -> int:
    """The deepest nesting of [ and { outside strings (no parsing: safe on any input)."""
    import re

    stripped = re.sub(r'"(?:[^"\\]|\\.)*"', '""', text)
    b = np.frombuffer(stripped.encode("utf-8", "replace"), np.uint8)
    step = np.isin(b, (91, 123)).astype(np.int64) - np.isin(b, (93, 125)).astype(np.int64)
    return int(np.cumsum(step).max()) if len(step) else 0


def parse_instances(text: str) -> list[dict]:
    if json_depth(text) > MAX_JSON_DEPTH:
        raise InputError(422, f"instances nest deeper than {MAX_JSON_DEPTH} levels: send a list of "
                              "{label|category_id, score, bbox, segmentation}")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(422, f"instances is not valid JSON ({e.msg} at position {e.pos})")
    except (RecursionError, ValueError) as e:
        raise InputError(422, f"instances could not be read as JSON ({type(e).__name__})")
    if isinstance(data, dict):
        data = data.get("instances")
    if not isinstance(data, list):
        raise InputError(422, "instances must be a JSON list of {label|category_id, score, bbox, segmentation}")
    if len(data) > MAX_INSTANCES:
        raise InputError(422, f"instances holds {len(data)} instances; at most {MAX_INSTANCES} are read")
    for i, inst in enumerate(data):
        if not isinstance(inst, dict) or ("label" not in inst and "category_id" not in inst):
            raise InputError(422, f"instance {i} needs a 'label' or a 'category_id'")
        if "segmentation" not in inst:
            raise InputError(422, f"instance {i} has no 'segmentation'")
        if "label" in inst and not isinstance(inst["label"], str):
            raise InputError(422, f"instance {i}: 'label' must be a string")
        if "category_id" in inst and not _exact_int(inst["category_id"]):
            raise InputError(422, f"instance {i}: 'category_id' must be an integer")
        if "score" in inst and not finite_number(inst["score"]):
            raise InputError(422, f"instance {i}: 'score' must be a finite number")
        if "bbox" in inst:
            b = inst["bbox"]
            if not (isinstance(b, list) and len(b) == 4 and all(finite_number(v) for v in b) and b[2] >= 0
                    and b[3] >= 0):
                raise InputError(422, f"instance {i}: 'bbox' must be four finite numbers [x, y, w, h], w, h >= 0")
        if not isinstance(inst["segmentation"], (dict, list)):
            raise InputError(422, f"instance {i}: 'segmentation' must be an RLE dict or a list of polygons")
    return data


def instance_mask(inst: dict, shape) -> np.ndarray:
    if "mask" in inst:  # already decoded (an external segmenter's instances)
        return np.asarray(inst["mask"], bool)
    seg = inst["segmentation"]
    if isinstance(seg, dict):
        return rle_decode(seg, shape)
    if isinstance(seg, list):
        return polygons_to_mask(seg, shape)
    raise InputError(422, "segmentation must be an RLE dict or a list of polygons")


def instance_box(inst: dict, shape) -> np.ndarray:
    """The instance's box: its ``bbox``, else its segmentation's (without making the mask)."""
    if "bbox" in inst and isinstance(inst["bbox"], (list, tuple)) and len(inst["bbox"]) == 4:
        return np.asarray(inst["bbox"], np.float64)
    if "mask" in inst:
        return mask_box(np.asarray(inst["mask"], bool))
    seg = inst["segmentation"]
    return rle_box(seg, shape) if isinstance(seg, dict) else polygon_box(seg, shape)


def _is_person(inst) -> bool:
    if "label" in inst:
        return str(inst["label"]).strip().lower() == "person"
    return inst["category_id"] == 0


def _overlap(a, b) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


def pick_masks(instances: list[dict], object_name: str, shape):
    """-> (human_mask or None, object_mask or None), by the documented rule. The choice is
    made from boxes; only the two chosen instances' masks are made."""
    score = lambda i: float(i.get("score", 1.0))  # noqa: E731
    insts = [i for i in instances if score(i) >= MIN_SCORE]
    people = sorted((i for i in insts if _is_person(i)), key=lambda i: -score(i))
    hbox = instance_box(people[0], shape) if people else None
    best, best_key = None, None
    for inst in insts:
        if _is_person(inst):
            continue
        match = str(inst.get("label", "")).strip().lower() == object_name.lower()
        over = hbox is not None and _overlap(instance_box(inst, shape), hbox)
        key = 2 * match + 1 * over + score(inst)
        if best_key is None or key > best_key:
            best, best_key = inst, key
    human = instance_mask(people[0], shape) if people else None
    obj = instance_mask(best, shape) if best is not None else None
    if human is not None and not human.any():
        human = None
    if obj is not None and not obj.any():
        obj = None
    return human, obj
