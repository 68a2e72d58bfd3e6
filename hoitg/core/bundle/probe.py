"""Photos made on the fly, for the runtime's probe inputs and the service benchmark (nothing downloaded)."""
from __future__ import annotations

import cv2
import numpy as np


def masked_photo(w=1920, h=1080, seed=0, restart_rows: int = 0):
    """A blurred-noise JPEG of ``w`` x ``h`` with a person's and an object's box masks (PNG), the
    boxes scaled with the photo: bytes as a client would send them. ``restart_rows``: a restart marker every
    that many MCU rows (as phone cameras' hardware encoders write them), none by default."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur((rng.random((h, w, 3)) * 255).astype(np.uint8), (9, 9), 3)
    sy, sx = h / 1080, w / 1920  # the boxes scale with the photo
    hm = np.zeros((h, w), np.uint8)
    hm[int(300 * sy):int(900 * sy), int(800 * sx):int(1100 * sx)] = 255
    om = np.zeros((h, w), np.uint8)
    om[int(600 * sy):int(900 * sy), int(1000 * sx):int(1300 * sx)] = 255
    enc = lambda a, ext, *o: cv2.imencode(ext, a, list(o))[1].tobytes()  # noqa: E731
    # OpenCV's default 4:2:0: an MCU is 16 px wide
    rst = (cv2.IMWRITE_JPEG_RST_INTERVAL, restart_rows * -(-w // 16)) if restart_rows else ()
    return enc(img, ".jpg", *rst), enc(hm, ".png"), enc(om, ".png")


def person_photo(w=1920, h=1080):
    """A 1080p JPEG with a real person in it (scikit-image's astronaut, scaled to the height, on a
    blurred copy of itself), or None without scikit-image (it comes with the train/dev extras)."""
    try:
        from skimage import data
    except ImportError:
        return None
    a = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
    canvas = cv2.GaussianBlur(cv2.resize(a, (w, h)), (0, 0), 25)
    side = min(w, h)
    x0 = (w - side) // 2
    canvas[:, x0:x0 + side] = cv2.resize(a, (side, side), interpolation=cv2.INTER_CUBIC)
    return cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()


def bundle_probe_crops(bundle) -> list | None:
    """The bundle's probe set (``probe/``, written by ``hoitg export`` or ``hoitg export-probe``):
    [(crop [1, 5, S, S] float32, object ids [1])], or None where the bundle has none."""
    from hoitg.core.bundle.bundle import BundleError

    entry = bundle.manifest.get("probe")
    if not entry:
        return None
    out = []
    for c in entry["crops"]:
        bgr, masks = cv2.imread(str(bundle.root / c["image"])), cv2.imread(str(bundle.root / c["masks"]))
        if bgr is None or masks is None or bgr.shape != masks.shape:
            raise BundleError(f"{bundle.root}: probe crop {c['image']} or {c['masks']} is unreadable or mismatched; "
                              "rewrite the probe set with 'hoitg export-probe'")
        if c["object"] not in bundle.catalog.names:
            raise BundleError(f"{bundle.root}: probe crop {c['image']} shows {c['object']!r}, not in the catalog")
        crop = np.empty((5,) + bgr.shape[:2], np.float32)
        crop[:3] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).transpose(2, 0, 1) / np.float32(255)
        crop[3], crop[4] = masks[..., 2] > 127, masks[..., 1] > 127
        out.append((crop[None], np.array([bundle.catalog.names.index(c["object"])])))
    return out
