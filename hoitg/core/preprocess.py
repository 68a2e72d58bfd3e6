"""Images and masks in, the network's 5-channel 512 crop out (numpy + OpenCV, no torch).

The reference's preprocessing: the interaction box (given, or the union of the two
masks' boxes) is made square about its centre and expanded 1.3x, then cropped and
warped to 512x512; the crop is RGB/255 and the masks binarised at 128.
"""
from __future__ import annotations

import io
import json
import math
import time
import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from hoitg.core.bundle import Preprocessing
from hoitg.core.errors import InputError
from hoitg.core.work_grid import mask_box, mask_boxes

DEFAULT = Preprocessing()  # the paper's values; a bundle's own come from Bundle.preprocessing


def sniff_image_type(data: bytes) -> str | None:
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    return None


# EXIF orientation (tag 0x0112) -> the steps that turn the stored pixels upright, as OpenCV's
# decoder applies them: transpose first where the tag swaps width and height, then flips
_ORIENT = {2: (False, 1), 3: (False, -1), 4: (False, 0), 5: (True, None), 6: (True, 1), 7: (True, -1), 8: (True, 0)}


def image_header(data: bytes, what: str = "image"):
    """-> (kind, (w, h) as stored, EXIF orientation 1..8, EXIF 35 mm-equivalent focal length in mm
    or None) from the header alone (PIL reads no pixels)."""
    if not data:
        raise InputError(400, f"{what} is empty: send a JPEG or PNG file")
    kind = sniff_image_type(data)
    if kind is None:
        raise InputError(415, f"{what} is not a JPEG or PNG file (send image/jpeg or image/png)")
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as im:
                size = im.size
                # JPEG APP1 or PNG eXIf: OpenCV turns both. PIL reads a PNG's EXIF by decoding the whole
                # file (the chunk may follow the pixels): only where the file has one (a 12 MP mask: 40 ms)
                orient, f35 = _exif_orientation_and_focal(im) if kind != "png" or b"eXIf" in data else (1, None)
    except Image.DecompressionBombError:
        # PIL refuses to open past 2x its pixel limit; the header still says the size
        size, orient, f35 = _header_size(data, kind), 1, None
        if size is None:
            raise InputError(413, f"{what} has too many pixels: downscale it")
    except Exception:
        raise InputError(400, f"{what} could not be read as {kind.upper()}: the file is corrupt or truncated")
    return kind, size, orient if orient in range(1, 9) else 1, f35


def _exif_orientation_and_focal(im):
    """EXIF orientation (tag 0x0112, default 1) and FocalLengthIn35mmFilm (0xA405 in the Exif IFD,
    mm, None when absent or implausible) of an open PIL image; unreadable EXIF counts as absent."""
    try:
        exif = im.getexif()
    except Exception:
        return 1, None
    try:
        orient = int(exif.get(0x0112, 1))
    except Exception:
        orient = 1
    try:
        v = exif.get_ifd(0x8769).get(0xA405)
        f35 = float(v) if v is not None else None
    except Exception:
        f35 = None
    return orient, (f35 if f35 and math.isfinite(f35) and 4 <= f35 <= 2000 else None)


def _header_size(data: bytes, kind: str):
    if kind == "png" and len(data) >= 24:
        import struct

        return struct.unpack(">II", data[16:24])
    return None


def check_pixels(w: int, h: int, what: str, max_megapixels: float) -> None:
    if w * h > max_megapixels * 1e6:
        raise InputError(413, f"{what} is {w}x{h} = {w * h / 1e6:.1f} megapixels; the limit is {max_megapixels:g} "
                              "megapixels: downscale it")


_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


REDUCTION_MARGIN = 2.0


def jpeg_reduction(crop_side_px: float, crop_px: int = 0) -> int:
    """The largest of 8, 4, 2 (else 1) by which a JPEG may be decoded smaller while the crop of
    ``crop_side_px`` photo pixels still has at least REDUCTION_MARGIN x ``crop_px`` (the network's input) of them."""
    crop_px = crop_px or DEFAULT.crop_px
    for r in (8, 4, 2):
        if crop_side_px / r >= REDUCTION_MARGIN * crop_px:
            return r
    return 1


def _turbo_jpeg(data: bytes, w: int, h: int, reduce: int, orientation: int):
    """A JPEG decoded by libjpeg-turbo through simplejpeg (the pixels OpenCV's decoder gives, bit for bit, in
    half the time; at 1/``reduce`` in the DCT domain), upright by its EXIF ``orientation`` as OpenCV turns
    it; None where simplejpeg is missing or refuses the file (CMYK, a damaged stream): OpenCV then decodes
    it as before."""
    try:
        import simplejpeg
    except ImportError:
        return None
    try:
        img = simplejpeg.decode_jpeg(data, colorspace="RGB", min_height=-(-h // reduce) if reduce > 1 else 0,
                                     min_width=-(-w // reduce) if reduce > 1 else 0)
    except (ValueError, RuntimeError):
        return None
    return orient_like_photo(img, orientation) if orientation != 1 else img


def decode_image(data: bytes, what: str = "image", max_megapixels: float = 20.0, grayscale: bool = False,
                 header=None, reduce: int = 1) -> np.ndarray:
    """JPEG/PNG bytes -> RGB uint8 [H,W,3] upright by its EXIF orientation (or, with
    ``grayscale``, [H,W]: the brightest colour channel, so a red or blue mask is not dark).
    The pixel count is checked from the header before any pixel is decoded (413)."""
    hdr = header or image_header(data, what)
    kind, (w, h) = hdr[:2]
    check_pixels(w, h, what, max_megapixels)
    if kind == "jpeg" and not grayscale:
        fast = _turbo_jpeg(data, w, h, reduce, hdr[2])
        if fast is not None:
            return fast
    if reduce > 1 and not grayscale and kind == "jpeg":
        img = cv2.imdecode(np.frombuffer(data, np.uint8), _REDUCED[reduce])
        if img is None:
            raise InputError(400, f"{what} could not be decoded as JPEG: the file is corrupt or truncated")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    # masks: as stored (a gray PNG stays one channel: no conversion), then the brightest colour
    # channel with OpenCV (numpy's max over a 1080p x 3 array costs ~90 ms; this, ~1 ms)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED if grayscale else cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(400, f"{what} could not be decoded as {kind.upper()}: the file is corrupt or truncated")
    if not grayscale:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return brightest_channel(img)


def brightest_channel(img: np.ndarray) -> np.ndarray:
    """uint8/uint16 gray or colour (alpha ignored) -> uint8 [H, W]: the largest colour channel."""
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return img
    chans = cv2.split(img[..., :3] if img.shape[2] >= 3 else img[..., :1])
    out = chans[0]
    for c in chans[1:]:
        out = cv2.max(out, c)
    return out


def orient_like_photo(mask: np.ndarray, orientation: int) -> np.ndarray:
    """Apply a photo's EXIF orientation to a mask given in the photo's stored (raw) layout."""
    if orientation not in _ORIENT:
        return mask
    transpose, flip = _ORIENT[orientation]
    if transpose:
        mask = mask.T if mask.ndim == 2 else mask.transpose(1, 0, 2)
    if flip is not None:
        mask = cv2.flip(np.ascontiguousarray(mask), flip)
    return np.ascontiguousarray(mask)


def load_json_field(value: str, what: str, max_depth: int = 3):
    """A form field's JSON text -> its value; 422 naming the field for bad JSON or nesting
    deeper than ``max_depth`` (checked before parsing: 5,000 nested brackets never reach json)."""
    from hoitg.core.instances import json_depth

    if json_depth(value) > max_depth:
        raise InputError(422, f"{what} nests deeper than {max_depth} levels")
    try:
        return json.loads(value)
    except json.JSONDecodeError as e:
        raise InputError(422, f"{what} is not valid JSON ({e.msg} at position {e.pos})")
    except (RecursionError, ValueError) as e:
        raise InputError(422, f"{what} could not be read as JSON ({type(e).__name__})")


def binarise_mask(mask: np.ndarray, shape: tuple, what: str, orientation: int = 1,
                  threshold: int = DEFAULT.mask_threshold) -> np.ndarray:
    """A decoded mask (gray or RGB) -> bool [H,W]; any colour channel >= ``threshold`` is foreground.
    A mask of the photo's stored size (before its EXIF orientation) is turned like the photo."""
    if mask.ndim == 3:
        mask = brightest_channel(mask)
    # a quarter-turn tag swaps width and height, so a mask of the stored size is recognisable; where
    # the sizes agree either way (flips, half turns, square photos) masks are taken as drawn on the
    # upright photo, as OpenCV and Detectron2 read it (docs/SERVICE.md)
    if orientation in (5, 6, 7, 8) and mask.shape[:2] == tuple(shape[:2])[::-1] and shape[0] != shape[1]:
        mask = orient_like_photo(mask, orientation)
    if mask.shape[:2] != tuple(shape[:2]):
        raise InputError(422, f"{what} is {mask.shape[1]}x{mask.shape[0]} but the image is {shape[1]}x{shape[0]}: "
                              "masks must have the image's size")
    out = mask >= threshold
    if not out.any():
        raise InputError(422, f"{what} is empty (no pixel with a colour channel >= {threshold}); send a "
                              "mask with the foreground in white (or any bright colour), or leave it out")
    return out


def union_box(boxes) -> np.ndarray:
    b = np.array(boxes, np.float64)
    x0, y0 = b[:, 0].min(), b[:, 1].min()
    x1, y1 = (b[:, 0] + b[:, 2]).max(), (b[:, 1] + b[:, 3]).max()
    return np.array([x0, y0, x1 - x0, y1 - y0])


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


def square_crop_box(bbox: np.ndarray, expansion: float = DEFAULT.box_expansion) -> np.ndarray:
    """[x, y, w, h] -> square [x0, y0, side] about its centre, expanded."""
    x, y, w, h = bbox
    cx, cy = x + w / 2, y + h / 2
    side = max(w, h) * expansion
    return np.array([cx - side / 2, cy - side / 2, side])


@dataclass
class Prepared:
    crop: np.ndarray  # [5, 512, 512] float32
    crop_box: np.ndarray  # [x0, y0, side] in original pixels
    image_size: tuple  # (w, h)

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


def warp_to_crop(image: np.ndarray, human_mask, object_mask, warp: np.ndarray, image_warp=None,
                 crop_px: int = DEFAULT.crop_px, threshold: int = DEFAULT.mask_threshold) -> np.ndarray:
    """RGB uint8 image and bool masks (or None) -> [5, crop_px, crop_px] float32 (RGB/255, masks {0,1}).
    ``image_warp``: the image's own map when it was decoded at another scale than the masks."""
    rgb = cv2.warpAffine(image, warp if image_warp is None else image_warp, (crop_px, crop_px),
                         flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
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
            bbox=None, reduce: int = 1, shape=None, pre=None, boxes=None) -> Prepared:
    """RGB image and bool masks (or None) -> the network input and the crop box. ``reduce``: the
    image was decoded at 1/reduce of the photo's ``shape`` (h, w); masks and boxes are the photo's.
    ``pre``: the bundle's preprocessing (``Bundle.preprocessing``; default: the reference's)."""

    pre = pre or Preprocessing()
    h, w = shape[:2] if shape is not None else image.shape[:2]
    crop_box = square_crop_box(interaction_box((h, w), human_mask, object_mask, bbox, boxes), pre.box_expansion)
    warp = crop_warp(crop_box, crop_px=pre.crop_px)
    image_warp = warp
    if reduce > 1:
        # reduced pixel i covers photo pixels [r i, r i + r): its centre is at r i + (r - 1) / 2
        r = float(reduce)
        image_warp = warp @ np.array([[r, 0, (r - 1) / 2], [0, r, (r - 1) / 2], [0, 0, 1]])
    crop = warp_to_crop(image, human_mask, object_mask, warp, image_warp, pre.crop_px, pre.mask_threshold)
    return Prepared(crop, crop_box, (w, h))


def combine_sources(sources) -> str:
    """Per-mask sources -> one ``masks.source``: the shared one, else both joined by '+'."""
    return "+".join(dict.fromkeys(s for s in sources if s != "none")) or "none"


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


# warnings about the masks an answer was made from (docs/SERVICE.md, "Masks")
TINY_MASK_FRACTION = 0.002  # of the photo's pixels
APART_FRACTION = 0.03  # of the photo's diagonal: masks farther apart "barely touch"
LOW_PERSON_CONFIDENCE = 0.7  # the person model's calibrated confidence (its score 0.6)


def mask_warnings(masks, sources, confidence, image_shape, boxes=None) -> list[str]:
    h, w = image_shape[:2]
    boxes = boxes or mask_boxes(masks)
    out = []
    names = ("human", "object")
    for k in range(2):
        m = masks[k]
        if m is None:
            out.append(f"no {names[k]} mask: the network saw a zero {names[k]} channel, and the answer is a "
                       f"guess; send {names[k]}_mask" + (" or object_box" if k == 1 else "") + " (or instances)")
            continue
        if sources[k] == "bundled_segmenter":
            out.append(f"the {names[k]} mask comes from the bundled segmenter, which was trained on synthetic "
                       "renders only: on a real photo check it (return_masks=1) and send "
                       + ("object_mask or object_box" if k == 1 else "human_mask") + " where it is wrong")
        bx, by, bw, bh = (int(v) for v in boxes[k])
        area = cv2.countNonZero(m[by:by + bh, bx:bx + bw].view(np.uint8))
        frac = area / (h * w)
        if frac < TINY_MASK_FRACTION:
            out.append(f"the {names[k]} mask is tiny ({area} px, {100 * frac:.2f}% of the photo): "
                       "the crop and the answer may be unreliable")
    if sources[0] == "person_model" and confidence[0] is not None and confidence[0] < LOW_PERSON_CONFIDENCE:
        out.append(f"the person model is unsure of the person (confidence {confidence[0]:.2f})")
    if masks[0] is not None and masks[1] is not None:
        d = int(max(3, APART_FRACTION * np.hypot(h, w)))
        if not _within(masks[0], masks[1], d, boxes):
            out.append(f"the human and object masks barely touch (more than {d} px apart): is this the object "
                       "the person is using?")
    return out


EARLY_DECODE_MAX_SIDE = 2048


class _Inline:
    """``prepare_inputs``' executor where the caller gives none: each task runs at once on the calling
    thread (no threads, nothing to shut down); a Reconstructor passes its own pool."""

    @staticmethod
    def submit(fn, *args):
        from concurrent.futures import Future

        f = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as e:  # noqa: BLE001 - handed to the caller by result(), as a pool would
            f.set_exception(e)
        return f


def _within(a: np.ndarray, b: np.ndarray, d: int, boxes) -> bool:
    """Whether any pixel of ``b`` lies within ``d`` px (a square) of ``a``: a dilation, but only
    over the part of the photo where both boxes (``boxes``: theirs), grown by ``d``, meet."""
    ax, ay, aw, ah = (int(v) for v in boxes[0])
    bx, by, bw, bh = (int(v) for v in boxes[1])
    x0, y0 = max(ax - d, bx), max(ay - d, by)
    x1, y1 = min(ax + aw + d, bx + bw), min(ay + ah + d, by + bh)
    if x1 <= x0 or y1 <= y0:
        return False
    if (a[y0:y1, x0:x1] & b[y0:y1, x0:x1]).any():  # they overlap: no need to grow a
        return True
    # the part of a that can reach the window, and the window
    sx0, sy0 = max(0, x0 - d), max(0, y0 - d)
    sub = a[sy0:y1 + d, sx0:x1 + d].astype(np.uint8)
    near = cv2.dilate(sub, np.ones((2 * d + 1, 2 * d + 1), np.uint8))[y0 - sy0:y1 - sy0, x0 - sx0:x1 - sx0]
    return bool((near.astype(bool) & b[y0:y1, x0:x1]).any())


def prepare_inputs(data: bytes, hm_bytes: bytes | None, om_bytes: bytes | None, instances: str | None, bbox,
                   object_name: str, max_megapixels: float = 20.0, object_id: int = 0, segmenter=None,
                   object_box=None, keypoints=None, want_landmarks: bool = False, reduced_decode: bool = False,
                   camera: dict | None = None, pre=None, pool=None):
    """Request bytes -> (Prepared, [human_mask, object_mask], mask info, time after decoding).

    Every field is checked (boxes, ``keypoints``, mask sizes) before masks are made or any
    segmenter runs; the parsed keypoints are in ``info["keypoints"]``. ``camera``: the request's
    intrinsics fields (``intrinsics``, ``focal_px``, ``focal_35mm``, as sent); with them, or an EXIF
    35 mm-equivalent focal length, ``info["camera"]`` is the real camera the answer is put in. ``want_landmarks`` (the
    refinement will use them): without ``keypoints`` the person model runs for its landmarks even
    when both masks were given (its mask is then not used).

    The one path from uploaded files to the network input: the service and the batch CLI use it
    (``hoitg evaluate`` runs the same MaskChain on its scenes' photos). Masks, in this order: given masks, given instances, then for the
    masks still missing the chain of ``segmenter`` (a ``hoitg.core.segment.MaskChain``: the
    external segmenter, the person model, GrabCut in ``object_box``, the bundled U-Net), else
    none (a zero mask channel). Mask info: ``{"source", "human", "object", "confidence",
    "segment_ms", "warnings", "person"}``. A photo-only request in which the person model finds
    no person is refused (422): the answer would have nothing to do with the photo.
    """
    from hoitg.core.segment import MaskChain, MaskState

    pre = pre or Preprocessing()
    header = image_header(data, "image")
    kind, (sw, sh), orient, exif_f35 = header
    check_pixels(sw, sh, "image", max_megapixels)
    shape = (sw, sh) if orient in (5, 6, 7, 8) else (sh, sw)  # (h, w) upright
    obox = parse_box(object_box, "object_box", shape)
    box = parse_box(bbox, "bbox", shape)
    real_camera = parse_camera(camera or {}, shape, exif_f35)
    try:
        kps = parse_keypoints(keypoints, shape[:2])
    except ValueError as e:
        raise InputError(422, str(e)) from None
    st = MaskState()
    # the photo decodes at once, beside the masks, unless a reduced decode may apply (it needs the
    # masks' box first; below 2048 px it would save at most a 1/2 reduction)
    pool = pool or _Inline  # the caller's (a Reconstructor's), else one after the other here
    early = pool.submit(decode_image, data, "image", max_megapixels, False, header) \
        if max(sw, sh) <= EARLY_DECODE_MAX_SIDE or not reduced_decode else None
    _given_masks(st, pool, hm_bytes, om_bytes, instances, object_name, shape, orient, max_megapixels, pre)
    pm = getattr(segmenter, "person_model", None)
    wants_person = want_landmarks and kps is None and pm is not None
    if early is not None:
        img, reduce, boxes = early.result(), 1, None
    else:
        img, reduce, boxes = _late_decode(data, header, st, box, shape, max_megapixels, pre,
                                          reduced_decode and kind == "jpeg", wants_person)
    t_decode = time.perf_counter()
    seg_s = 0.0
    if any(m is None for m in st.masks):  # without segmenters the chain still runs GrabCut in object_box
        seg_s = (segmenter if segmenter is not None else MaskChain()).run(img, st, object_id, object_name, obox)
    landmark_warning = None
    if wants_person and st.person is None and not st.person_model_ran:
        t = time.perf_counter()
        st.person, landmark_warning = find_landmarks(pm, img, st.masks[0], reduce)
        seg_s += time.perf_counter() - t
    if boxes is None:  # the masks are final now (where the reduction found both, they were then)
        boxes = mask_boxes(st.masks)
    if st.masks[0] is None and st.person_model_ran:
        raise InputError(422, "no person found in the photo: the person model saw none. Send the person's mask "
                              "(human_mask) or instances with a person, or a photo in which the person is visible")
    info = _mask_info(st, shape, boxes, seg_s, landmark_warning)
    info.update(keypoints=kps, decoded_at=f"1/{reduce}", camera=real_camera)
    if st.sources[1] == "object_box":  # the box the object's mask was cut from: evidence for the object fit too
        info["object_box"] = [float(v) for v in obox]
    return prepare(img, st.masks[0], st.masks[1], box, reduce, shape, pre, boxes), st.masks, info, t_decode


def _given_masks(st, pool, hm_bytes, om_bytes, instances, object_name, shape, orient, max_megapixels, pre) -> None:
    """The masks a request sends (PNG files, else COCO instances) into the mask state ``st``."""
    from hoitg.core import instances as inst

    if hm_bytes is not None or om_bytes is not None:
        given = [(k, raw, what) for k, (raw, what) in enumerate(((hm_bytes, "human_mask"), (om_bytes, "object_mask")))
                 if raw is not None]
        # two PNG masks decode at once (OpenCV lets go of the GIL): ~6 ms each at 1080p
        decode = lambda g: binarise_mask(decode_image(g[1], g[2], max_megapixels, grayscale=True), shape,  # noqa: E731
                                         g[2], orient, pre.mask_threshold)
        # the first on the pool (beside the photo), the last here: three decodes on two cores, none waiting
        pending = [pool.submit(decode, g) for g in given[:-1]]
        last = decode(given[-1])
        decoded = [f.result() for f in pending] + [last]
        for (k, _, _), m in zip(given, decoded):
            st.set(k, m, "given", 1.0)
    elif instances:
        found = list(inst.pick_masks(inst.parse_instances(instances), object_name, shape))
        if found[0] is None and found[1] is None:
            raise InputError(422, "instances hold neither a person nor an object mask")
        for k in range(2):
            if found[k] is not None:
                st.set(k, found[k], "instances", 1.0)


def _late_decode(data, header, st, box, shape, max_megapixels, pre, may_reduce: bool, wants_person: bool):
    """The photo decoded after the masks -> (RGB, reduction, the masks' boxes or None). With ``reduced_decode``
    (off by default), where both masks are known and so the crop box is, a JPEG larger than 2048 px is decoded
    in the DCT domain at 1/2, 1/4 or 1/8 of its size while the network's input still gets REDUCTION_MARGIN x its
    size from it, and the person model (when it runs, for the landmarks) as much as its own input of the person.
    It saves little beside the exact decode, and moves the answers about 4x what re-encoding the photo does
    (docs/SERVICE.md, "Large photos")."""
    reduce, boxes = 1, None
    if may_reduce and all(m is not None for m in st.masks):
        boxes = mask_boxes(st.masks)
        side = square_crop_box(interaction_box(shape, *st.masks, box, boxes), pre.box_expansion)[2]
        reduce = jpeg_reduction(side, pre.crop_px)
        if wants_person:  # BlazePose's landmark crop: the person's box, squared and expanded 1.25x
            _, _, pw, ph = boxes[0]
            from hoitg.core.person import LANDMARK_PX, ROI_SCALE

            reduce = min(reduce, jpeg_reduction(ROI_SCALE * max(pw, ph), LANDMARK_PX))
    return decode_image(data, "image", max_megapixels, header=header, reduce=reduce), reduce, boxes


def _mask_info(st, shape, boxes, seg_s: float, landmark_warning) -> dict:
    """The answer's ``masks`` facts from the final mask state: sources, confidence, time, warnings, person."""
    info = {"source": combine_sources(st.sources), "human": st.sources[0], "object": st.sources[1],
            "confidence": {"human": st.confidence[0], "object": st.confidence[1]},
            "segment_ms": round(seg_s * 1000, 2),
            "warnings": mask_warnings(st.masks, st.sources, st.confidence, shape, boxes)}
    info["warnings"].extend(st.notes)
    if landmark_warning:
        info["warnings"].append(landmark_warning)
    if st.person_fallback:
        info["warnings"].insert(0, "the person model found no person; the person's mask comes from the bundled "
                                   "segmenter instead: check it (return_masks=1) or send human_mask")
    if st.person is not None:
        info["person"] = person_summary(st.person)
    return info


SENSOR_35MM_DIAGONAL_MM = 43.2666  # a 36 x 24 mm frame
LANDMARKS_ON_MASK = 0.6  # share of the visible landmarks that must lie on (near) the given person mask


def find_landmarks(person_model, img: np.ndarray, person_mask: np.ndarray | None, reduce: int = 1):
    """The person model's landmarks for the person of ``person_mask`` (or anyone, without one) ->
    (PersonResult or None, a warning or None): landmarks mostly off the given mask are another
    person's (or a wrong detection) and are not used.

    (Tried in session 6: running the landmark model on the mask's own region where the detector
    finds nobody. On the first 50 fresh renders it fitted 48% of the people instead of 30% and made
    the 3D worse: PA-MPJPE +4.5%, Chamfer +4% / +9%, object translation +14%; not kept.)"""
    def in_photo(p):  # ``img`` was decoded at 1/reduce: back to the photo's pixels
        return p.scaled(reduce) if p is not None and reduce > 1 else p

    person = in_photo(person_model.run(img))
    if person is None or person_mask is None:
        return person, None
    share = landmarks_on_mask(person, person_mask)
    if share >= LANDMARKS_ON_MASK:
        return person, None
    # the detector's most confident person is someone else: the detection that overlaps the mask's person,
    # else (the detector keys on faces: a person seen from behind) the landmark model on the mask's box; kept
    # only where those landmarks lie on the mask
    x, y, bw, bh = mask_box(person_mask)
    xyxy = np.array([x, y, x + bw, y + bh]) / reduce
    for find in (lambda: person_model.run(img, prefer_xyxy=xyxy), lambda: person_model.run_in_box(img, xyxy)):
        other = in_photo(find())
        if other is not None and landmarks_on_mask(other, person_mask) >= LANDMARKS_ON_MASK:
            return other, None
    return None, (f"the person model's landmarks lie mostly off the given human mask ({100 * share:.0f}% on it): "
                  "another person? They were not used; send keypoints for this person")


def landmarks_on_mask(person, mask: np.ndarray, margin_fraction: float = 0.03) -> float:
    """The share of the person model's visible landmarks (visibility >= 0.5) within a margin (3%
    of the mask's box size) of ``mask``; 1.0 when none is visible."""
    pts = [(x, y) for (x, y, _), v in zip(person.landmarks_px, person.visibility) if v >= 0.5]
    if not pts:
        return 1.0
    bx, by, bw, bh = mask_box(mask)
    d = max(2, int(margin_fraction * max(bw, bh)))
    h, w = mask.shape
    sub_x0, sub_y0 = max(0, int(bx) - d), max(0, int(by) - d)
    sub = mask[sub_y0:min(h, int(by + bh) + d), sub_x0:min(w, int(bx + bw) + d)].astype(np.uint8)
    near = cv2.dilate(sub, np.ones((2 * d + 1, 2 * d + 1), np.uint8)).astype(bool)
    hits = 0
    for x, y in pts:
        u, v = int(round(x)) - sub_x0, int(round(y)) - sub_y0
        hits += 0 <= v < near.shape[0] and 0 <= u < near.shape[1] and bool(near[v, u])
    return hits / len(pts)


def _number(value, what: str):
    from hoitg.core.instances import finite_number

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


def person_summary(p) -> dict:
    """The person model's answer in JSON terms (33 BlazePose landmarks, photo px)."""
    from hoitg.core.person import LANDMARK_NAMES

    return {"model": "mediapipe-blazepose", "score": round(p.score, 4), "presence": round(p.presence, 4),
            "box_xyxy": [round(float(v), 2) for v in p.box_xyxy], "landmark_names": LANDMARK_NAMES,
            "landmarks_px": [[round(float(x), 2), round(float(y), 2), round(float(v), 4)]
                             for (x, y, _), v in zip(p.landmarks_px, p.visibility)],
            "world_landmarks_m": np.round(p.world_m.astype(np.float64), 4).tolist()}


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
