"""Appearance randomisation for ``hoitg synth`` (``--appearance on``, the default for new data).

Our flat-shaded renders look nothing like photos; a segmenter trained on them alone fires on
dark chairs and shadows. This module varies everything about a render's look and nothing about
its geometry: textured backgrounds and floors (value noise, stripes, tiles, gradients, and the
real photos scikit-image ships, where it is installed), skin/cloth/object colours with
textures, the light's direction, intensity and colour, camera blur, sensor noise, white
balance and JPEG quality. It draws from its own random stream, so a seed's scenes keep their
geometry (poses, objects, camera, masks) with or without it.
"""
from __future__ import annotations

from contextlib import contextmanager
from functools import lru_cache

import cv2
import numpy as np

# scikit-image's sample photos that its wheel ships (read from its data folder, so nothing is ever
# downloaded), without people in them: a person in the backdrop would be background in the
# masks, the opposite of what the segmenter must learn
BACKDROP_FILES = ("brick.png", "cell.png", "chelsea.png", "clock_motion.png", "coffee.png", "coins.png", "color.png",
                  "grass.png", "gravel.png", "horse.png", "hubble_deep_field.jpg", "ihc.png", "logo.png",
                  "microaneurysms.png", "moon.png", "motorcycle_left.png", "page.png", "retina.jpg", "rocket.jpg",
                  "text.png", "chessboard_RGB.png")


PHOTO_BACKDROPS = True  # False: procedural backdrops only (see ``procedural_backdrops``)


@contextmanager
def procedural_backdrops():
    """Scenes made inside draw no photo backdrops: for images that are shipped (the bundle's probe
    set), which must hold nothing of third-party photos, whatever their licences."""
    global PHOTO_BACKDROPS
    old, PHOTO_BACKDROPS = PHOTO_BACKDROPS, False
    try:
        yield
    finally:
        PHOTO_BACKDROPS = old


@lru_cache(maxsize=1)
def backdrops() -> tuple:
    """The real photos available as backdrops (RGB uint8); empty without scikit-image."""
    try:
        import skimage
    except ImportError:
        return ()
    from pathlib import Path

    folder = Path(skimage.__file__).parent / "data"
    out = []
    for name in BACKDROP_FILES:
        im = cv2.imread(str(folder / name), cv2.IMREAD_COLOR)
        if im is not None:
            out.append(np.ascontiguousarray(cv2.cvtColor(im, cv2.COLOR_BGR2RGB)))
    return tuple(out)


def value_noise(rng, h: int, w: int, octaves: int = 4) -> np.ndarray:
    """Multi-scale smooth noise in [0, 1], [h, w]."""
    acc = np.zeros((h, w))
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 2 ** (o + rng.integers(1, 3))
        small = rng.random((cells + 1, cells + 1))
        acc += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    acc /= total
    return np.clip((acc - acc.min()) / max(np.ptp(acc), 1e-9), 0, 1)


def pattern(rng, h: int, w: int) -> np.ndarray:
    """One procedural texture, RGB float [h, w, 3] in 0..255."""
    c1, c2 = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
    kind = rng.choice(["noise", "stripes", "tiles", "gradient", "noise_stripes"])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    if kind == "noise":
        t = value_noise(rng, h, w)
    elif kind in ("stripes", "noise_stripes"):
        a = rng.uniform(0, np.pi)
        period = rng.uniform(6, 80)
        t = 0.5 + 0.5 * np.sign(np.sin((xx * np.cos(a) + yy * np.sin(a)) * 2 * np.pi / period))
        if kind == "noise_stripes":
            t = 0.6 * t + 0.4 * value_noise(rng, h, w)
    elif kind == "tiles":
        s = rng.uniform(10, 90)
        t = ((np.floor(xx / s) + np.floor(yy / s)) % 2).astype(np.float64)
        t = np.maximum(t, ((xx % s) < 2) | ((yy % s) < 2))  # grout lines
    else:
        a = rng.uniform(0, 2 * np.pi)
        t = xx * np.cos(a) + yy * np.sin(a)
        t = (t - t.min()) / max(np.ptp(t), 1e-9)
    return c1 * (1 - t[..., None]) + c2 * t[..., None]


def backdrop(rng, h: int, w: int) -> np.ndarray:
    """A background: a real photo (random crop, flip, tint) or a procedural pattern, with a floor."""
    photos = backdrops() if PHOTO_BACKDROPS else ()
    if photos and rng.random() < 0.45:
        im = photos[rng.integers(len(photos))]
        s = max(h / im.shape[0], w / im.shape[1]) * rng.uniform(1.0, 2.0)
        im = cv2.resize(im, (max(w, int(im.shape[1] * s) + 1), max(h, int(im.shape[0] * s) + 1)))
        y0, x0 = rng.integers(0, im.shape[0] - h + 1), rng.integers(0, im.shape[1] - w + 1)
        bg = im[y0:y0 + h, x0:x0 + w].astype(np.float64)
        if rng.random() < 0.5:
            bg = bg[:, ::-1]
        bg = bg * rng.uniform(0.6, 1.3, 3)
    else:
        bg = pattern(rng, h, w)
    if rng.random() < 0.7:  # a floor: another texture in perspective below a horizon
        horizon = int(h * rng.uniform(0.35, 0.8))
        tex = pattern(rng, h, w)
        src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
        spread = rng.uniform(0.2, 0.45) * w
        dst = np.float32([[spread, horizon], [w - spread, horizon], [w * 1.6, h], [-w * 0.6, h]])
        floor = cv2.warpPerspective(tex, cv2.getPerspectiveTransform(src, dst), (w, h), borderMode=cv2.BORDER_REFLECT)
        bg[horizon:] = floor[horizon:]
    return np.clip(bg, 0, 255)


def surface_texture(rng, h: int, w: int, strength: float) -> np.ndarray:
    """A multiplicative texture (about 1) for cloth, skin or object pixels, [h, w, 1]."""
    if rng.random() < 0.5:
        t = value_noise(rng, h, w)
    else:
        a, period = rng.uniform(0, np.pi), rng.uniform(4, 30)
        yy, xx = np.mgrid[0:h, 0:w]
        t = 0.5 + 0.5 * np.sin((xx * np.cos(a) + yy * np.sin(a)) * 2 * np.pi / period)
    return (1 + strength * (t - 0.5))[..., None]


def light(rng) -> dict:
    """The rasteriser's light: direction (towards the scene), ambient share, intensity, colour."""
    d = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.9, 0.3), -rng.uniform(0.3, 1.0)])
    return {"direction": d / np.linalg.norm(d), "ambient": rng.uniform(0.15, 0.6),
            "intensity": rng.uniform(0.6, 1.3), "colour": rng.uniform(0.8, 1.2, 3)}


def finish(rng, img: np.ndarray) -> np.ndarray:
    """Camera effects on the composed float image -> RGB uint8: white balance, blur, noise, JPEG."""
    img = img * rng.uniform(0.85, 1.15, 3) * rng.uniform(0.75, 1.25)
    if rng.random() < 0.5:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.8))
    elif rng.random() < 0.3:  # motion blur
        k = int(rng.integers(3, 9))
        kernel = np.zeros((k, k))
        kernel[k // 2] = 1
        rot = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), rng.uniform(0, 180), 1)
        kernel = cv2.warpAffine(kernel, rot, (k, k))
        img = cv2.filter2D(img, -1, kernel / max(kernel.sum(), 1e-9))
    img = img + rng.normal(0, rng.uniform(1, 10), img.shape)
    out = np.clip(img, 0, 255).astype(np.uint8)
    q = int(rng.integers(35, 96))
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, q])
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
