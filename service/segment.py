"""Masks when the user sends none: the bundled segmenter and external Detectron-style ONNX
instance segmenters (numpy + OpenCV + onnxruntime, no torch).

The bundled segmenter (``segmenter.onnx``, trained by ``hoitg train-segmenter``) takes the
whole photo letterboxed to a square (``size`` px, padded at the right/bottom) and the
requested object id, and returns two logit maps (human, object) of that square.

An external segmenter is any ONNX instance segmentation model with Detectron2-style
outputs: boxes [N,4] (x0, y0, x1, y1 in input pixels), classes [N], scores [N] and masks,
either full-image [N,(1,)H,W] or per-box [N,(1,)M,M] (Mask R-CNN's 28x28, pasted into
their boxes). Its instances go through the same picker as the ``instances`` form field
(``hoitg.service.instances.pick_masks``). A JSON file describes its input and outputs
(docs/SERVICE.md, "Masks").
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

# COCO's 80 thing classes in Detectron2's contiguous order (class 0 = person)
COCO_CLASSES = (
    "person bicycle car motorcycle airplane bus train truck boat traffic_light fire_hydrant stop_sign "
    "parking_meter bench bird cat dog horse sheep cow elephant bear zebra giraffe backpack umbrella handbag tie "
    "suitcase frisbee skis snowboard sports_ball kite baseball_bat baseball_glove skateboard surfboard "
    "tennis_racket bottle wine_glass cup fork knife spoon bowl banana apple sandwich orange broccoli carrot "
    "hot_dog pizza donut cake chair couch potted_plant bed dining_table toilet tv laptop mouse remote keyboard "
    "cell_phone microwave oven toaster sink refrigerator book clock vase scissors teddy_bear hair_drier toothbrush"
).split()


class SegmenterError(ValueError):
    """A segmenter file or its description is unusable."""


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
    import onnxruntime as ort

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise SegmenterError(f"{path} could not be loaded as an ONNX model ({str(e).splitlines()[0][:200]}); "
                             "check the file or export it again") from e


class BundledSegmenter:
    """The bundle's ``segmenter.onnx``: (image, object id) -> (human mask, object mask)."""

    source = "bundled_segmenter"

    def __init__(self, path: Path, meta: dict, threads: int = 0):
        self.meta = meta
        self.size = int(meta["input_size"])
        self.session = _session(path, threads)

    def __call__(self, image: np.ndarray, object_id: int, object_name: str = ""):
        x, inner = letterbox(image, self.size)
        logits = self.session.run(None, {"image": x[None], "object_id": np.array([object_id], np.int64)})[0][0]
        masks = [unletterbox(logits[k], inner, image.shape) for k in range(2)]
        return [m if m.any() else None for m in masks]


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
        from hoitg.service.instances import pick_masks

        insts = self.instances(image)
        aliases = self.cfg.object_labels.get(object_name, [])
        aliases = [aliases] if isinstance(aliases, str) else list(aliases)
        for inst in insts:  # a class the user maps to the requested object counts as a label match
            if inst["label"] in aliases:
                inst["label"] = object_name
        return list(pick_masks(insts, object_name, image.shape))


class MaskChain:
    """The segmenters to try, in order (the configured external one, then the bundled one)."""

    def __init__(self, segmenters=()):
        self.segmenters = list(segmenters)

    def __bool__(self):
        return bool(self.segmenters)

    @property
    def names(self) -> list[str]:
        return [s.source for s in self.segmenters]

    def fill(self, image: np.ndarray, masks: list, sources: list, object_id: int, object_name: str) -> float:
        """Fill the missing masks (None) from the first segmenter that finds them; returns seconds spent."""
        t = time.perf_counter()
        for seg in self.segmenters:
            if all(m is not None for m in masks):
                break
            found = seg(image, object_id, object_name)
            for k in range(2):
                if masks[k] is None and found[k] is not None:
                    masks[k], sources[k] = found[k], seg.source
        return time.perf_counter() - t


def build_chain(bundle=None, external: Path | None = None, external_config: Path | None = None,
                use_bundled: bool = True, threads: int = 0) -> MaskChain:
    segs = []
    if external:
        segs.append(ExternalSegmenter(Path(external), ExternalConfig.load(external_config), threads))
    if use_bundled and bundle is not None and bundle.path("segmenter") is not None:
        segs.append(BundledSegmenter(bundle.path("segmenter"), bundle.manifest["segmenter"], threads))
    return MaskChain(segs)
