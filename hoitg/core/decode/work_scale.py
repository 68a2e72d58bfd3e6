"""Large photos worked at 1/2, 1/4 or 1/8 of their size.

The network sees a square crop of ``crop_px`` (the bundle's preprocessing) and the person model a view of
the person of ``LANDMARK_PX``, so a phone photo's crop box (often 2000-5000 px) holds many more pixels than
either uses. Where both masks come as files, a request is worked on the photo reduced by k, the largest of
8, 4 and 2 that leaves the crop box at least ``crop_px`` and the person's landmark view (1.25x the person's
box) at least ``LANDMARK_PX``; k is chosen from the masks read coarsely first (every 2nd-8th pixel, by the
photo's size), so before the photo is decoded. The reduction is the same whichever way the photo is read:

- the photo: each k x k block's mean (edges replicated). A JPEG over 2048 px is decoded at 1/k in the DCT
  domain (libjpeg-turbo), which gives that mean within the noise of re-encoding the photo (docs/SERVICE.md,
  "Large photos"); any other photo is decoded in full and averaged down;
- the masks: each block's middle pixel (``min(k i + k // 2, size - 1)``). A PNG mask whose rows are filtered
  with None or Sub (what OpenCV writes) is unfiltered at those rows only (``png_rows``); any other is decoded
  in full and sampled.

Everything after (the mask chain's checks, the crop, the fits) runs in the reduced photo's pixels, and the
answer's pixel quantities (camera, crop box, landmarks, landmark errors) are put back in the photo's: a
reduced pixel i covers photo pixels [k i, k i + k), so its centre is at k i + (k - 1) / 2.

Why a reduction at all, beside the cost: the crop was a bilinear sample of the full photo, which at 4x and
more reads one pixel in 16 and aliases; the block mean is what a camera of 1/k the resolution would have
seen, as the network's training renders were."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from hoitg.core.decode.png_rows import sample_columns

SCALES = (8, 4, 2)  # libjpeg-turbo's DCT-domain reductions


@dataclass(frozen=True)
class WorkScale:
    """A photo of ``photo_hw`` (upright h, w) worked at 1/``k``."""

    k: int
    photo_hw: tuple

    @property
    def hw(self) -> tuple:
        return tuple(-(-int(n) // self.k) for n in self.photo_hw)

    def to_work(self, xy):
        """Photo px (points) -> work px."""
        return (np.asarray(xy, np.float64) + 0.5) / self.k - 0.5

    def to_photo(self, xy):
        """Work px (points) -> photo px."""
        return np.asarray(xy, np.float64) * self.k + (self.k - 1) / 2

    def box_to_work(self, box):
        """[x, y, w, h] (photo px) -> work px: the corner as a point, the sizes scaled."""
        if box is None:
            return None
        b = np.asarray(box, np.float64)
        return np.concatenate([self.to_work(b[:2]), b[2:] / self.k])


def sample_indices(n: int, k: int) -> np.ndarray:
    """The photo rows (or columns) of length ``n`` a mask reduced by ``k`` keeps: each block's middle one."""
    return np.minimum(np.arange(-(-n // k)) * k + k // 2, n - 1)


def sample_mask(mask: np.ndarray, k: int) -> np.ndarray:
    """A photo-sized mask reduced by ``k``: each k x k block's middle pixel (what ``png_rows`` reads)."""
    if k == 1:
        return mask
    return np.ascontiguousarray(sample_columns(mask[sample_indices(mask.shape[0], k)], k))


def reduce_image(img: np.ndarray, k: int) -> np.ndarray:
    """An RGB photo reduced by ``k``: each k x k block's mean rounded half to even (as numpy's rint), the last
    blocks filled by replicating the edge (as a JPEG encoder pads its blocks). OpenCV's uint8 area mean rounds
    halves up: +0.125 of a grey level on average at 1/2, which moved the object 0.1 mm more than the DCT-domain
    decoding's mean does; the same mean of the inverted photo rounds them down, and where the two differ (a
    half) the even one is kept."""
    if k == 1:
        return img
    h, w = img.shape[:2]
    ph, pw = -(-h // k) * k, -(-w // k) * k
    if (ph, pw) != (h, w):
        img = cv2.copyMakeBorder(img, 0, ph - h, 0, pw - w, cv2.BORDER_REPLICATE)
    size = (pw // k, ph // k)
    up = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    down = cv2.bitwise_not(cv2.resize(cv2.bitwise_not(img), size, interpolation=cv2.INTER_AREA))
    return cv2.subtract(up, cv2.bitwise_and(cv2.subtract(up, down), up))  # a half: up - 1 where up is odd


def choose_scale(crop_side_px: float, person_side_px: float | None, crop_px: int, person_px: int) -> int:
    """The largest of 8, 4, 2 (else 1) that leaves the crop box ``crop_side_px`` at least ``crop_px`` and the
    person's landmark view ``person_side_px`` (None: no person) at least ``person_px``."""
    for k in SCALES:
        if crop_side_px / k >= crop_px and (person_side_px is None or person_side_px / k >= person_px):
            return k
    return 1
