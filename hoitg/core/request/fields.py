"""A request's form fields parsed and checked: JSON fields (with a depth limit), boxes, the camera's
intrinsics, keypoints. Errors are InputError(422) naming the field."""
from __future__ import annotations

import json
import math

import numpy as np

from hoitg.core.common.errors import InputError


def load_json_field(value: str, what: str, max_depth: int = 3):
    """A form field's JSON text -> its value; 422 naming the field for bad JSON or nesting
    deeper than ``max_depth`` (checked before parsing: 5,000 nested brackets never reach json)."""
    from hoitg.core.masks.instances import json_depth

    if json_depth(value) > max_depth:
        raise InputError(422, f"{what} nests deeper than {max_depth} levels")
    try:
        return json.loads(value)
    except json.JSONDecodeError as e:
        raise InputError(422, f"{what} is not valid JSON ({e.msg} at position {e.pos})")
    except (RecursionError, ValueError) as e:
        raise InputError(422, f"{what} could not be read as JSON ({type(e).__name__})")


def validate_bbox(bbox, image_shape) -> np.ndarray:
    try:
        b = np.asarray(bbox, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(422, f"bbox must be four numbers [x, y, w, h], got {bbox!r}")
    h, w = image_shape[:2]
    if b.shape != (4,) or not np.all(np.isfinite(b)):
        raise InputError(422, f"bbox must be four finite numbers [x, y, w, h], got {bbox!r}")
    if b[2] <= 1 or b[3] <= 1:
        raise InputError(422, f"bbox {b.tolist()} has a width or height <= 1 px")
    if max(b[2], b[3]) > 10 * max(h, w):  # 1e308 would reach the camera as an infinite focal length
        raise InputError(422, f"bbox {b.tolist()} is more than 10 times the {w}x{h} image's size")
    if b[0] >= w or b[1] >= h or b[0] + b[2] <= 0 or b[1] + b[3] <= 0:
        raise InputError(422, f"bbox {b.tolist()} lies outside the {w}x{h} image")
    return b


def parse_box(value, what: str, image_shape):
    """A box form value ([x, y, w, h] JSON, "x,y,w,h", or a sequence) -> validated array, or None."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    if isinstance(value, (list, tuple, np.ndarray)):
        box = list(value)
    else:
        if len(value) > 1000:
            raise InputError(422, f"{what} must be [x, y, w, h] (JSON) or x,y,w,h; got {len(value)} characters")
        try:
            box = load_json_field(value, what, 2) if value.strip().startswith("[") else [float(v) for v in
                                                                                        value.split(",")]
        except ValueError:
            raise InputError(422, f"{what} must be [x, y, w, h] (JSON) or x,y,w,h, got {value!r}")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (box if isinstance(box, list)
                                                                                       else [None])):
            raise InputError(422, f"{what} must be four numbers [x, y, w, h], got {value!r}")
    try:
        return validate_bbox(box, image_shape)
    except InputError as e:
        raise InputError(422, e.message.replace("bbox", what, 1)) from None


SENSOR_35MM_DIAGONAL_MM = 43.2666  # a 36 x 24 mm frame


def _number(value, what: str):
    from hoitg.core.masks.instances import finite_number

    if isinstance(value, (int, float, list, tuple)) and not isinstance(value, bool):
        v = list(value) if isinstance(value, tuple) else value
    elif isinstance(value, str) and value.strip():
        try:
            v = load_json_field(value, what, 1)
        except InputError:
            raise InputError(422, f"{what} must be a number or a JSON list of numbers, got {value[:40]!r}") from None
    else:
        return None
    vals = v if isinstance(v, list) else [v]
    if not vals or not all(finite_number(x) for x in vals):
        raise InputError(422, f"{what} must be finite numbers, got {str(value)[:40]!r}")
    return [float(x) for x in vals]


def parse_camera(fields: dict, shape, exif_focal_35mm: float | None = None) -> dict | None:
    """The request's intrinsics (``intrinsics`` [fx, fy, cx, cy] > ``focal_px`` f or [fx, fy] >
    ``focal_35mm``), else the photo's EXIF 35 mm-equivalent focal length, else None (the crop's
    virtual camera). Photo px; the principal point defaults to the photo's centre."""
    h, w = shape[:2]
    centre = [w / 2.0, h / 2.0]
    diag = math.hypot(w, h)
    got = None
    intr = _number(fields.get("intrinsics"), "intrinsics")
    if intr is not None:
        if len(intr) != 4:
            raise InputError(422, f"intrinsics must be [fx, fy, cx, cy], got {len(intr)} numbers")
        got = (intr[:2], intr[2:], "request", "intrinsics [fx, fy, cx, cy] sent with the request")
    if got is None:
        f = _number(fields.get("focal_px"), "focal_px")
        if f is not None:
            if len(f) not in (1, 2):
                raise InputError(422, "focal_px must be one number or [fx, fy]")
            got = (f * (3 - len(f)), centre, "request", "focal_px sent with the request; principal point at the "
                                                        "photo's centre")
    if got is None:
        f35 = _number(fields.get("focal_35mm"), "focal_35mm")
        if f35 is not None:
            if len(f35) != 1:
                raise InputError(422, "focal_35mm must be one number (mm)")
            fp = f35[0] * diag / SENSOR_35MM_DIAGONAL_MM
            got = ([fp, fp], centre, "request", f"focal_35mm = {f35[0]:g} mm sent with the request (35 mm-"
                                                 "equivalent, on the photo's diagonal)")
    if got is None and exif_focal_35mm is not None:
        fp = exif_focal_35mm * diag / SENSOR_35MM_DIAGONAL_MM
        got = ([fp, fp], centre, "exif", f"the photo's EXIF FocalLengthIn35mmFilm = {exif_focal_35mm:g} mm (on its "
                                          "diagonal); principal point at its centre")
    if got is None:
        return None
    focal, principal, source, why = got
    side = max(w, h)
    if not all(0.05 * side <= f <= 50 * side for f in focal):
        raise InputError(422, f"the focal length {focal} px is implausible for a {w}x{h} photo (between "
                              f"{0.05 * side:g} and {50 * side:g} px)")
    if not (-0.5 * w <= principal[0] <= 1.5 * w and -0.5 * h <= principal[1] <= 1.5 * h):
        raise InputError(422, f"the principal point {principal} lies far outside the {w}x{h} photo")
    return {"focal_px": focal, "principal_px": principal, "source": source, "why": why}


def parse_keypoints(value, image_hw) -> tuple[list, str] | None:
    """A request's ``keypoints``: JSON [[x, y, score], ...] with 17 (COCO) or 33 (BlazePose) rows,
    photo px -> (rows, "coco17" | "blazepose33"); ValueError with what is wrong."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    rows = load_json_field(value, "keypoints", 2) if isinstance(value, str) else value
    if not isinstance(rows, list) or len(rows) not in (17, 33):
        n = len(rows) if isinstance(rows, list) else type(rows).__name__
        raise ValueError(f"keypoints must list 17 (COCO) or 33 (BlazePose) [x, y, score] rows, got {n}")
    h, w = image_hw
    out = []
    for i, r in enumerate(rows):
        if not isinstance(r, (list, tuple)) or len(r) != 3 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in r):
            raise ValueError(f"keypoints[{i}] must be [x, y, score] numbers, got {r!r}")
        x, y, sc = (float(v) for v in r)
        if not all(math.isfinite(v) for v in (x, y, sc)):
            raise ValueError(f"keypoints[{i}] has a non-finite value: {r!r}")
        if not 0 <= sc <= 1:
            raise ValueError(f"keypoints[{i}] score {sc} is outside 0..1")
        if sc > 0 and not (-0.1 * w <= x <= 1.1 * w and -0.1 * h <= y <= 1.1 * h):
            raise ValueError(f"keypoints[{i}] ({x:g}, {y:g}) lies outside the {w}x{h} photo")
        out.append((x, y, sc))
    return out, ("coco17" if len(rows) == 17 else "blazepose33")
