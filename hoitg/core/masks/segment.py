"""Masks when the user sends none: the bundled segmenter and external Detectron-style ONNX
instance segmenters (numpy + OpenCV + onnxruntime, no torch).

The bundled segmenter (``segmenter.onnx``, trained by ``hoitg train-segmenter``) takes the
whole photo letterboxed to a square (``size`` px, padded at the right/bottom) and the
requested object id, and returns two logit maps (human, object) of that square.

An external segmenter is any ONNX instance segmentation model with Detectron2-style
outputs: boxes [N,4] (x0, y0, x1, y1 in input pixels), classes [N], scores [N] and masks,
either full-image [N,(1,)H,W] or per-box [N,(1,)M,M] (Mask R-CNN's 28x28, pasted into
their boxes). Its instances go through the same picker as the ``instances`` form field
(``hoitg.core.masks.instances.pick_masks``). A JSON file describes its input and outputs
(docs/SERVICE.md, "Masks").
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from hoitg.core.common.errors import SegmenterError
from hoitg.core.common.work_grid import box_pixels

# COCO's 80 thing classes in Detectron2's contiguous order (class 0 = person)
COCO_CLASSES = (
    "person bicycle car motorcycle airplane bus train truck boat traffic_light fire_hydrant stop_sign "
    "parking_meter bench bird cat dog horse sheep cow elephant bear zebra giraffe backpack umbrella handbag tie "
    "suitcase frisbee skis snowboard sports_ball kite baseball_bat baseball_glove skateboard surfboard "
    "tennis_racket bottle wine_glass cup fork knife spoon bowl banana apple sandwich orange broccoli carrot "
    "hot_dog pizza donut cake chair couch potted_plant bed dining_table toilet tv laptop mouse remote keyboard "
    "cell_phone microwave oven toaster sink refrigerator book clock vase scissors teddy_bear hair_drier toothbrush"
).split()


def letterbox(image: np.ndarray, size: int):
    """RGB uint8 [H,W,3] -> (float32 [3,size,size] in 0..1, (h', w') of the image inside)."""
    h, w = image.shape[:2]
    s = size / max(h, w)
    nh, nw = max(1, round(h * s)), max(1, round(w * s))
    small = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    out = np.zeros((size, size, 3), np.uint8)
    out[:nh, :nw] = small
    return out.astype(np.float32).transpose(2, 0, 1) / 255.0, (nh, nw)


def unletterbox(logits: np.ndarray, inner: tuple, shape: tuple) -> np.ndarray:
    """Logit map [size,size] -> bool [H,W] of the original image (logit > 0)."""
    nh, nw = inner
    crop = np.ascontiguousarray(logits[:nh, :nw], np.float32)
    return cv2.resize(crop, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR) > 0


def _session(path: Path, threads: int):
    from hoitg.core.runtime.onnx_session import open_session

    return open_session(path, threads, SegmenterError, spin=False)


def _main_parts(mask: np.ndarray, keep: float = 0.25) -> np.ndarray:
    """The connected parts of a mask at least ``keep`` of the largest one's area: specks a
    segmenter scatters over a photo would widen the crop to all of it; an object split in two by
    the person in front of it keeps both halves."""
    if not mask.any():
        return mask
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask
    area = stats[1:, cv2.CC_STAT_AREA]
    good = np.nonzero(area >= keep * area.max())[0] + 1
    return np.isin(lab, good)


class BundledSegmenter:
    """The bundle's ``segmenter.onnx``: (image, object id[, person mask]) -> (human mask, object mask).

    A segmenter exported with ``person_mask_input`` also takes the person's mask when it is known
    (zeros when not), so that it only has to find the object next to that person."""

    source = "bundled_segmenter"

    def __init__(self, path: Path, meta: dict, threads: int = 0):
        self.meta = meta
        self.size = int(meta["input_size"])
        self.person_input = bool(meta.get("person_mask_input", False))
        self.session = _session(path, threads)

    def run(self, image: np.ndarray, object_id: int, human_mask: np.ndarray | None = None):
        """-> ([human, object] bool masks or None, [mean probability inside each mask or None])."""
        x, inner = letterbox(image, self.size)
        feed = {"image": x[None], "object_id": np.array([object_id], np.int64)}
        if self.person_input:
            hm = np.zeros((1, 1, self.size, self.size), np.float32)
            if human_mask is not None:
                nh, nw = inner
                hm[0, 0, :nh, :nw] = cv2.resize(human_mask.astype(np.uint8), (nw, nh),
                                                interpolation=cv2.INTER_NEAREST)
            feed["human_mask"] = hm
        logits = self.session.run(None, feed)[0][0]
        masks, conf = [], []
        for k in range(2):
            m = _main_parts(unletterbox(logits[k], inner, image.shape))
            nh, nw = inner
            p = 1 / (1 + np.exp(-np.clip(logits[k, :nh, :nw], -30, 30)))
            inside = p > 0.5
            masks.append(m if m.any() else None)
            conf.append(float(p[inside].mean()) if inside.any() else None)
        return masks, conf

    def __call__(self, image: np.ndarray, object_id: int, object_name: str = ""):
        return self.run(image, object_id)[0]


class PersonSegmenter:
    """The bundle's person model (MediaPipe BlazePose on ONNX, ``hoitg.core.masks.person``): the
    person's mask, its 33 landmarks and the detector's score."""

    source = "person_model"

    def __init__(self, detector: Path, landmarks: Path, threads: int = 0):
        from hoitg.core.masks.person import PersonModel

        self.model = PersonModel(detector, landmarks, threads)

    def run(self, image: np.ndarray, prefer_xyxy=None):
        """-> PersonResult or None (no person in the photo)."""
        return self.model.run(image, prefer_xyxy)

    def run_in_box(self, image: np.ndarray, xyxy):
        """-> PersonResult or None: the landmark model on a person's box (``PersonModel.run_in_box``)."""
        return self.model.run_in_box(image, xyxy)


@dataclass
class ExternalConfig:
    """How to feed an external instance segmenter and read its outputs (a JSON file)."""

    input_name: str | None = None  # default: the model's first input
    layout: str = "chw"  # "chw" (Detectron2's exported models: one image) or "nchw" (a batch of one)
    channels: str = "bgr"  # Detectron2 default; torchvision models take "rgb"
    scale: float = 1.0  # pixel values 0..255 multiplied by this (1/255 for 0..1 inputs)
    dtype: str = "float32"  # or "uint8"
    max_side: int | None = None  # resize so the longer side is at most this (boxes/masks are mapped back)
    outputs: dict = field(default_factory=lambda: {"boxes": 0, "classes": 1, "scores": 2, "masks": 3})
    class_names: list = field(default_factory=lambda: list(COCO_CLASSES))
    mask_threshold: float = 0.5
    object_labels: dict = field(default_factory=dict)  # catalog name -> class name(s) that count as that object

    @classmethod
    def load(cls, path: Path | None) -> "ExternalConfig":
        if path is None:
            return cls()
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SegmenterError(f"segmenter config {path}: {e}") from e
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise SegmenterError(f"segmenter config {path}: unknown keys {sorted(unknown)}; "
                                 f"known: {sorted(cls.__dataclass_fields__)}")
        cfg = cls(**data)
        if cfg.layout not in ("chw", "nchw") or cfg.channels not in ("rgb", "bgr") or cfg.dtype not in ("float32", "uint8"):
            raise SegmenterError(f"segmenter config {path}: layout must be chw|nchw, channels rgb|bgr, "
                                 "dtype float32|uint8")
        if set(cfg.outputs) != {"boxes", "classes", "scores", "masks"}:
            raise SegmenterError(f"segmenter config {path}: outputs must name boxes, classes, scores and masks "
                                 "(output names or indices)")
        return cfg


def paste_box_mask(prob: np.ndarray, box: np.ndarray, shape: tuple, threshold: float) -> np.ndarray:
    """A per-box mask [M,M] (Mask R-CNN) -> bool [H,W]: resized into its box, thresholded."""
    h, w = shape[:2]
    x0, y0, x1, y1 = box
    out = np.zeros((h, w), bool)
    bw, bh = max(1, int(round(x1 - x0))), max(1, int(round(y1 - y0)))
    m = cv2.resize(np.ascontiguousarray(prob, np.float32), (bw, bh), interpolation=cv2.INTER_LINEAR) >= threshold
    xa, ya = int(round(x0)), int(round(y0))
    sx0, sy0 = max(0, -xa), max(0, -ya)
    dx0, dy0 = max(0, xa), max(0, ya)
    dx1, dy1 = min(w, xa + bw), min(h, ya + bh)
    if dx1 > dx0 and dy1 > dy0:
        out[dy0:dy1, dx0:dx1] = m[sy0:sy0 + dy1 - dy0, sx0:sx0 + dx1 - dx0]
    return out


class ExternalSegmenter:
    """A user's ONNX instance segmenter with Detectron2-style outputs; the instance picker
    of the ``instances`` form field chooses the person and the object."""

    source = "external_segmenter"

    def __init__(self, path: Path, config: ExternalConfig | None = None, threads: int = 0):
        self.path = Path(path)
        if not self.path.is_file():
            raise SegmenterError(f"external segmenter {self.path} not found")
        self.cfg = config or ExternalConfig()
        self.session = _session(self.path, threads)
        inputs = self.session.get_inputs()
        self.input_name = self.cfg.input_name or inputs[0].name
        if self.input_name not in [i.name for i in inputs]:
            raise SegmenterError(f"{self.path} has no input {self.input_name!r} (it has {[i.name for i in inputs]})")
        names = [o.name for o in self.session.get_outputs()]
        self.out_index = {}
        for key, ref in self.cfg.outputs.items():
            if isinstance(ref, int):
                if not 0 <= ref < len(names):
                    raise SegmenterError(f"{self.path}: output index {ref} ({key}) out of range ({len(names)} outputs)")
                self.out_index[key] = ref
            elif ref in names:
                self.out_index[key] = names.index(ref)
            else:
                raise SegmenterError(f"{self.path} has no output {ref!r} for {key} (it has {names})")

    def instances(self, image: np.ndarray) -> list[dict]:
        """RGB uint8 [H,W,3] -> instance dicts with decoded ``mask`` (bool [H,W])."""
        h, w = image.shape[:2]
        s = 1.0
        x = image
        if self.cfg.max_side and max(h, w) > self.cfg.max_side:
            s = self.cfg.max_side / max(h, w)
            x = cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
        if self.cfg.channels == "bgr":
            x = x[..., ::-1]
        x = x.transpose(2, 0, 1)
        x = (x.astype(np.float32) * self.cfg.scale) if self.cfg.dtype == "float32" else x.astype(np.uint8)
        if self.cfg.layout == "nchw":
            x = x[None]
        outs = self.session.run(None, {self.input_name: np.ascontiguousarray(x)})
        boxes, classes, scores, masks = (np.asarray(outs[self.out_index[k]])
                                         for k in ("boxes", "classes", "scores", "masks"))
        boxes = boxes.reshape(-1, 4).astype(np.float64) / s
        classes, scores = classes.reshape(-1).astype(np.int64), scores.reshape(-1).astype(np.float64)
        if masks.ndim == 4:
            masks = masks[:, 0]
        insts = []
        for k in range(len(boxes)):
            m = masks[k].astype(np.float32)
            if m.shape == tuple(x.shape[-2:]):  # full-image masks at the model's input size
                full = cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR) >= self.cfg.mask_threshold
            else:
                full = paste_box_mask(m, boxes[k], (h, w), self.cfg.mask_threshold)
            c = int(classes[k])
            label = self.cfg.class_names[c] if 0 <= c < len(self.cfg.class_names) else str(c)
            x0, y0, x1, y1 = boxes[k]
            insts.append({"label": label, "score": float(scores[k]), "bbox": [x0, y0, x1 - x0, y1 - y0], "mask": full})
        return insts

    def __call__(self, image: np.ndarray, object_id: int, object_name: str = ""):
        from hoitg.core.masks.instances import pick_masks

        insts = self.instances(image)
        aliases = self.cfg.object_labels.get(object_name, [])
        aliases = [aliases] if isinstance(aliases, str) else list(aliases)
        for inst in insts:  # a class the user maps to the requested object counts as a label match
            if inst["label"] in aliases:
                inst["label"] = object_name
        return list(pick_masks(insts, object_name, image.shape))


@dataclass
class MaskState:
    """The two masks of a request as the chain fills them: mask (bool [H,W] or None), where it
    came from, how sure that source is (0..1), and the person model's landmarks when it ran."""

    masks: list = field(default_factory=lambda: [None, None])
    sources: list = field(default_factory=lambda: ["none", "none"])
    confidence: list = field(default_factory=lambda: [None, None])
    person: object = None  # hoitg.core.masks.person.PersonResult
    person_model_ran: bool = False
    person_fallback: bool = False  # the person model saw no one; the U-Net's person mask was used
    notes: list = field(default_factory=list)  # warnings for the answer about how a mask was made

    def set(self, k: int, mask, source: str, confidence):
        self.masks[k], self.sources[k] = mask, source
        self.confidence[k] = None if confidence is None else round(float(confidence), 4)


GRABCUT_MIN_FILL = 0.05  # of the box: a GrabCut cut smaller than this found no object in it
# the masks' confidence: the mean IoU each way of cutting measured against the real photos' own masks
# (docs/SERVICE.md, "Masks": hoitg evaluate --photos, box-only requests)
GRABCUT_CONFIDENCE, BOX_CONFIDENCE = 0.46, 0.49
# the person model's mask: IoU ~ 0.55 + 0.25 x its score on the real photos (score 0.77-0.98, IoU 0.67-0.86);
# the U-Net's object mask, trained on renders only: IoU ~ 0.12 x its score on them (scores 0.78-0.93, IoU 0-0.5)
PERSON_CONFIDENCE = (0.55, 0.25)
UNET_OBJECT_CONFIDENCE_SCALE = 0.12


def person_confidence(score: float) -> float:
    """The person model's mask confidence (an expected IoU) from its score."""
    a, b = PERSON_CONFIDENCE
    return a + b * float(score)


def grabcut_object(image: np.ndarray, box, human_mask: np.ndarray | None, iterations: int = 4,
                   max_side: int = 320, margin: float = 0.4):
    """The object inside ``box`` ([x, y, w, h], photo px) -> (bool mask, how) or None (a box outside the
    photo). OpenCV's GrabCut on the box grown by ``margin`` on each side (where it learns the background's
    colours), at most ``max_side`` px on the longer side: outside the box is sure background, inside it
    probable foreground but the person's pixels probable background (the person in front of the object is
    not the object; colour may still claim a pixel a loose mask gave the person), OpenCV's random generator
    seeded (the same request, the same mask). ``how`` is
    "grabcut"; or "box" where GrabCut found nothing or less than GRABCUT_MIN_FILL of the box (an object
    of the person's colours, a thin frame): the box less the person's pixels (all of it if the person
    covers it) is the mask then, and the answer says so."""
    h, w = image.shape[:2]
    x, y, bw, bh = (float(v) for v in box)
    rx0, ry0 = int(max(0, np.floor(x - margin * bw))), int(max(0, np.floor(y - margin * bh)))
    rx1, ry1 = int(min(w, np.ceil(x + bw + margin * bw))), int(min(h, np.ceil(y + bh + margin * bh)))
    if rx1 - rx0 < 2 or ry1 - ry0 < 2:
        return None
    inside = box_pixels(box, (h, w))
    if not inside.any():
        return None
    roi = image[ry0:ry1, rx0:rx1]
    s = min(1.0, max_side / max(roi.shape[:2]))
    sw, sh = max(2, round(roi.shape[1] * s)), max(2, round(roi.shape[0] * s))
    img = cv2.resize(roi, (sw, sh), interpolation=cv2.INTER_AREA) if s < 1 else roi
    bx0, by0 = int(np.clip(np.floor((x - rx0) * s), 0, sw - 1)), int(np.clip(np.floor((y - ry0) * s), 0, sh - 1))
    bx1, by1 = int(np.clip(np.ceil((x + bw - rx0) * s), bx0 + 1, sw)), int(np.clip(np.ceil((y + bh - ry0) * s), by0 + 1, sh))
    mask = np.full((sh, sw), cv2.GC_BGD, np.uint8)
    mask[by0:by1, bx0:bx1] = cv2.GC_PR_FGD
    if human_mask is not None:
        hm = cv2.resize(human_mask[ry0:ry1, rx0:rx1].astype(np.uint8), (sw, sh), interpolation=cv2.INTER_NEAREST)
        mask[hm.astype(bool) & (mask == cv2.GC_PR_FGD)] = cv2.GC_PR_BGD
    cut = None
    if (mask == cv2.GC_BGD).sum() >= 10:
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        try:
            # GrabCut's colour models start from k-means on OpenCV's (thread-local) random generator: seeded,
            # the same request gives the same mask (unseeded, one request in twelve came back with another)
            cv2.setRNGSeed(0)
            cv2.grabCut(cv2.cvtColor(img, cv2.COLOR_RGB2BGR), mask, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
            fg = ((mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)).astype(np.uint8)
            if s < 1:
                fg = cv2.resize(fg, (rx1 - rx0, ry1 - ry0), interpolation=cv2.INTER_NEAREST)
            cut = np.zeros((h, w), bool)
            cut[ry0:ry1, rx0:rx1] = fg.astype(bool)
            cut &= inside
        except cv2.error:
            cut = None  # a box GrabCut cannot model (e.g. one colour only)
    if cut is not None and cut.sum() >= GRABCUT_MIN_FILL * inside.sum():
        return cut, "grabcut"
    rest = inside & ~human_mask if human_mask is not None else inside
    return (rest if rest.sum() >= GRABCUT_MIN_FILL * inside.sum() else inside), "box"


UNET_PERSON_FALLBACK = 0.85  # mean probability inside the U-Net's person mask needed without the person model


class MaskChain:
    """The segmenters to try for the masks a request did not send (docs/SERVICE.md, "Masks").

    Person: the configured external segmenter, then the person model, then the bundled U-Net
    (where the person model saw no one, only when the U-Net is sure: it has seen renders only). Object: the external
    segmenter, then GrabCut in the request's ``object_box``, then the bundled U-Net (given the
    person's mask as an extra input)."""

    def __init__(self, segmenters=()):
        self.segmenters = list(segmenters)

    def __bool__(self):
        return bool(self.segmenters)

    @property
    def names(self) -> list[str]:
        return [s.source for s in self.segmenters]

    def _get(self, cls):
        return next((s for s in self.segmenters if isinstance(s, cls)), None)

    @property
    def person_model(self):
        return self._get(PersonSegmenter)

    def run(self, image: np.ndarray, state: MaskState, object_id: int, object_name: str,
            object_box=None) -> float:
        """Fill ``state``'s missing masks; returns the seconds spent."""
        t = time.perf_counter()
        ext = self._get(ExternalSegmenter)
        if ext is not None and any(m is None for m in state.masks):
            found = ext(image, object_id, object_name)
            for k in range(2):
                if state.masks[k] is None and found[k] is not None:
                    state.set(k, found[k], ext.source, None)
        person = self.person_model
        if person is not None and state.masks[0] is None:
            res = person.run(image)
            state.person_model_ran = True
            if res is not None and res.mask.any():
                state.person = res
                state.set(0, res.mask, person.source, person_confidence(res.score))
        if state.masks[1] is None and object_box is not None:
            cut = grabcut_object(image, object_box, state.masks[0])
            if cut is not None:
                m, how = cut
                state.set(1, m, "object_box", GRABCUT_CONFIDENCE if how == "grabcut" else BOX_CONFIDENCE)
                if how == "box":
                    state.notes.append("GrabCut found no object in object_box (its colours may match the person's or "
                                       "the background's): the object's mask is the box less the person; send "
                                       "object_mask for a better answer")
        unet = self._get(BundledSegmenter)
        if unet is not None and any(m is None for m in state.masks):
            masks, conf = unet.run(image, object_id, state.masks[0])
            if state.masks[0] is None and masks[0] is not None:
                # where the person model saw no one, the U-Net's person counts only when it is sure
                # (it has seen renders only: on photos it fires on dark furniture and shadows)
                if person is None or (conf[0] or 0) >= UNET_PERSON_FALLBACK:
                    state.set(0, masks[0], unet.source, conf[0])
                    if person is not None:
                        state.person_fallback = True
            if state.masks[1] is None and masks[1] is not None:
                state.set(1, masks[1], unet.source, None if conf[1] is None else UNET_OBJECT_CONFIDENCE_SCALE * conf[1])
        return time.perf_counter() - t


def build_chain(bundle=None, external: Path | None = None, external_config: Path | None = None,
                use_bundled: bool = True, threads: int = 0, use_person_model: bool = True) -> MaskChain:
    segs = []
    if external:
        segs.append(ExternalSegmenter(Path(external), ExternalConfig.load(external_config), threads))
    if use_person_model and bundle is not None and bundle.manifest.get("person_model"):
        files = bundle.manifest["person_model"]["files"]
        segs.append(PersonSegmenter(bundle.root / files["detector"], bundle.root / files["landmarks"], threads))
    if use_bundled and bundle is not None and bundle.path("segmenter") is not None:
        segs.append(BundledSegmenter(bundle.path("segmenter"), bundle.manifest["segmenter"], threads))
    return MaskChain(segs)


def seg_options(args) -> dict:
    """The CLI's segmenter flags -> keyword arguments of :func:`build_chain`."""
    return {"external": getattr(args, "segmenter", None), "external_config": getattr(args, "segmenter_config", None),
            "use_bundled": not getattr(args, "no_bundled_segmenter", False),
            "use_person_model": not getattr(args, "no_person_model", False)}
