"""What is checked of the final masks: their warnings (tiny, apart, low confidence), whether the person
model's landmarks belong to the given person mask, and the person model's answer in JSON terms."""
from __future__ import annotations

import cv2
import numpy as np

from hoitg.core.common.work_grid import mask_box, mask_boxes


def combine_sources(sources) -> str:
    """Per-mask sources -> one ``masks.source``: the shared one, else both joined by '+'."""
    return "+".join(dict.fromkeys(s for s in sources if s != "none")) or "none"


# warnings about the masks an answer was made from (docs/SERVICE.md, "Masks")
TINY_MASK_FRACTION = 0.002  # of the photo's pixels


APART_FRACTION = 0.03  # of the photo's diagonal: masks farther apart "barely touch"


LOW_PERSON_CONFIDENCE = 0.7  # the person model's calibrated confidence (its score 0.6)


def mask_warnings(masks, sources, confidence, image_shape, boxes=None, scale: int = 1) -> list[str]:
    """``scale``: the masks are the photo's reduced by that (hoitg.core.decode.work_scale): the pixels the
    warnings count are the photo's."""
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
            out.append(f"the {names[k]} mask is tiny ({area * scale * scale} px, {100 * frac:.2f}% of the photo): "
                       "the crop and the answer may be unreliable")
    if sources[0] == "person_model" and confidence[0] is not None and confidence[0] < LOW_PERSON_CONFIDENCE:
        out.append(f"the person model is unsure of the person (confidence {confidence[0]:.2f})")
    if masks[0] is not None and masks[1] is not None:
        d = int(max(3, APART_FRACTION * np.hypot(h, w)))
        if not _within(masks[0], masks[1], d, boxes):
            out.append(f"the human and object masks barely touch (more than {d * scale} px apart): is this the object "
                       "the person is using?")
    return out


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


LANDMARKS_ON_MASK = 0.6  # share of the visible landmarks that must lie on (near) the given person mask


def find_landmarks(person_model, img: np.ndarray, person_mask: np.ndarray | None):
    """The person model's landmarks for the person of ``person_mask`` (or anyone, without one) ->
    (PersonResult or None, a warning or None): landmarks mostly off the given mask are another
    person's (or a wrong detection) and are not used.

    (Tried in session 6: running the landmark model on the mask's own region where the detector
    finds nobody. On the first 50 fresh renders it fitted 48% of the people instead of 30% and made
    the 3D worse: PA-MPJPE +4.5%, Chamfer +4% / +9%, object translation +14%; not kept.)"""
    person = person_model.run(img)
    if person is None or person_mask is None:
        return person, None
    share = landmarks_on_mask(person, person_mask)
    if share >= LANDMARKS_ON_MASK:
        return person, None
    # the detector's most confident person is someone else: the detection that overlaps the mask's person,
    # else (the detector keys on faces: a person seen from behind) the landmark model on the mask's box; kept
    # only where those landmarks lie on the mask
    x, y, bw, bh = mask_box(person_mask)
    xyxy = np.array([x, y, x + bw, y + bh])
    for find in (lambda: person_model.run(img, prefer_xyxy=xyxy), lambda: person_model.run_in_box(img, xyxy)):
        other = find()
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


def person_summary(p) -> dict:
    """The person model's answer in JSON terms (33 BlazePose landmarks, photo px)."""
    from hoitg.core.masks.person import LANDMARK_NAMES

    return {"model": "mediapipe-blazepose", "score": round(p.score, 4), "presence": round(p.presence, 4),
            "box_xyxy": [round(float(v), 2) for v in p.box_xyxy], "landmark_names": LANDMARK_NAMES,
            "landmarks_px": [[round(float(x), 2), round(float(y), 2), round(float(v), 4)]
                             for (x, y, _), v in zip(p.landmarks_px, p.visibility)],
            "world_landmarks_m": np.round(p.world_m.astype(np.float64), 4).tolist()}
