"""The photo's and the masks' bytes decoded: the file kind, EXIF orientation and focal length, the size
limit, libjpeg-turbo (DCT-reduced where asked), masks binarised and turned like the photo."""
from __future__ import annotations

import io
import math
import warnings

import cv2
import numpy as np

from hoitg.core.bundle.bundle import PAPER_PREPROCESSING as DEFAULT
from hoitg.core.common.errors import InputError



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


def decode_reduced(data: bytes, header, ws, max_megapixels: float) -> np.ndarray:
    """The photo at its work scale ``ws`` (``hoitg.core.decode.work_scale.WorkScale``): a JPEG decoded at 1/k
    in the DCT domain by libjpeg-turbo where its blocks lie as the upright photo's (no EXIF flip, or sides
    that are multiples of k), else decoded in full and averaged down."""
    from hoitg.core.decode.work_scale import reduce_image

    kind, (w, h), orient = header[:3]
    k = ws.k
    if k > 1 and kind == "jpeg" and (orient == 1 or (w % k == 0 and h % k == 0)):
        img = decode_image(data, "image", max_megapixels, header=header, reduce=k)
        if img.shape[:2] == tuple(ws.hw):
            return img
    return reduce_image(decode_image(data, "image", max_megapixels, header=header), k)


def _turbo_jpeg(data: bytes, w: int, h: int, reduce: int, orientation: int):
    """A JPEG decoded by libjpeg-turbo through simplejpeg (the pixels OpenCV's decoder gives, bit for bit, in
    half the time; at 1/``reduce`` in the DCT domain), upright by its EXIF ``orientation`` as OpenCV turns
    it; None where simplejpeg is missing or refuses the file (CMYK, a damaged stream): OpenCV then decodes
    it as before."""
    try:
        import simplejpeg
    except ImportError:
        return None
    from hoitg.core.decode.jpeg_bands import decode_in_bands

    try:
        # a large file with restart markers: two bands at once (the same pixels), else the whole stream
        img = decode_in_bands(data, lambda band, min_w: simplejpeg.decode_jpeg(band, colorspace="RGB", min_width=min_w,
                                                                                min_height=1), reduce)
        if img is None:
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
