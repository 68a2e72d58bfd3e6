"""The person model: MediaPipe BlazePose (detector -> rotated region -> landmarks + mask), on ONNX.

Torch-free and mediapipe-free: onnxruntime runs the two networks converted from MediaPipe's own
TFLite files (``python -m hoitg.model.export.build_person``), and this module reproduces the steps of
MediaPipe's CPU pose graph around them (``pose_detection_cpu``, ``pose_detection_to_roi``,
``pose_landmark_by_roi_cpu`` with static images):

1. detector input: the whole photo letterboxed to 224x224 (aspect kept, zero border), [-1, 1];
2. 2254 SSD anchors (strides 8, 16, 32, 32, 32; two per cell and layer; fixed size), boxes and
   4 keypoints decoded, scores sigmoid (clipped at +-100), kept from 0.5, weighted NMS at IoU 0.3,
   the first detection only, letterbox removed;
3. region: centred on keypoint 0 (hips), side 2x its distance to keypoint 1, turned so that the
   body points up (target 90 degrees), squared on the long side and scaled 1.25;
4. landmark input: that rotated square warped to 256x256 (replicated border), [0, 1];
5. 39 landmarks (33 kept) x, y, z, visibility, presence (sigmoid); x, y refined by the 64x64
   heatmaps (7x7 window, from confidence 0.5); projected back through the region; 39 world
   landmarks (metres, hips-centred) rotated by the region; the 256x256 segmentation logits
   sigmoid-ed and warped back to the photo (zero border).

The warps use OpenCV's own ``boxPoints`` / ``getPerspectiveTransform`` / ``warpPerspective`` and
``warpAffine`` as MediaPipe's CPU calculators do, so the answers match MediaPipe's
(tests/test_person.py checks against mediapipe itself).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hoitg.core.common.joints import BLAZEPOSE_NAMES as LANDMARK_NAMES  # BlazePose's 33, in its order

DETECTOR_PX = 224
PREFER_MIN_IOU = 0.3  # a detection is the preferred person's where its box overlaps theirs this much
LANDMARK_PX = 256
NUM_LANDMARKS = 33
MIN_DETECTION_SCORE = 0.5
NMS_IOU = 0.3
ROI_SCALE = 1.25
MIN_POSE_PRESENCE = 0.5
HEATMAP_KERNEL = 7
HEATMAP_MIN_CONFIDENCE = 0.5
PERSON_PROBABILITY = 0.5
LANDMARK_BORDER = cv2.BORDER_REPLICATE


def ssd_anchors() -> np.ndarray:
    """[2254, 2] anchor centres (x, y), normalised, in the detector's output order."""
    strides = [8, 16, 32, 32, 32]
    out, layer = [], 0
    while layer < len(strides):
        same = layer
        per_cell = 0
        while same < len(strides) and strides[same] == strides[layer]:
            per_cell += 2  # aspect ratio 1.0 and the interpolated-scale anchor
            same += 1
        fm = math.ceil(DETECTOR_PX / strides[layer])
        ys, xs = np.meshgrid(np.arange(fm), np.arange(fm), indexing="ij")
        cells = np.stack([(xs.ravel() + 0.5) / fm, (ys.ravel() + 0.5) / fm], 1)
        out.append(np.repeat(cells, per_cell, axis=0))
        layer = same
    return np.concatenate(out).astype(np.float32)


@dataclass
class Region:
    """A rotated rectangle in photo pixels (MediaPipe's RotatedRect)."""
    cx: float
    cy: float
    w: float
    h: float
    rotation: float  # radians

    def warp(self, image: np.ndarray, out_px: int, border: int) -> np.ndarray:
        """The region resampled to out_px x out_px, as MediaPipe's OpenCV image-to-tensor converter."""
        rect = ((self.cx, self.cy), (self.w, self.h), self.rotation * 180.0 / math.pi)
        src = cv2.boxPoints(rect).astype(np.float32)
        dst = np.array([[0, out_px], [0, 0], [out_px, 0], [out_px, out_px]], np.float32)
        m = cv2.getPerspectiveTransform(src, dst)
        return cv2.warpPerspective(image, m, (out_px, out_px), flags=cv2.INTER_LINEAR, borderMode=border)

    def to_photo_matrix(self, image_w: int, image_h: int) -> np.ndarray:
        """3x3: normalised region coordinates (u, v in [0, 1]) -> normalised photo coordinates."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        a, b = self.w, self.h
        return np.array([
            [a * c / image_w, -b * s / image_w, (-0.5 * a * c + 0.5 * b * s + self.cx) / image_w],
            [a * s / image_h, b * c / image_h, (-0.5 * b * c - 0.5 * a * s + self.cy) / image_h],
            [0, 0, 1]], np.float64)


@dataclass
class PersonResult:
    score: float  # the detector's score of the chosen detection
    presence: float  # the landmark model's pose-presence score
    box_xyxy: np.ndarray  # [4] detection box, photo px
    region: Region
    landmarks_px: np.ndarray  # [33, 3] x, y (photo px), z (same scale as x, hips ~0)
    visibility: np.ndarray  # [33]
    landmark_presence: np.ndarray  # [33]
    world_m: np.ndarray  # [33, 3] metres, about the hips, camera-aligned axes
    mask_prob: np.ndarray  # [H, W] float32 in [0, 1]

    @property
    def mask(self) -> np.ndarray:
        return self.mask_prob > PERSON_PROBABILITY


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.clip(x, -80, 80)))


class PersonModel:
    """The two BlazePose ONNX networks and MediaPipe's pipeline around them."""

    def __init__(self, detector: Path, landmarks: Path, threads: int = 1):
        from hoitg.core.runtime.onnx_session import open_session
        from hoitg.core.common.errors import SegmenterError

        self.detector_path, self.landmarks_path = Path(detector), Path(landmarks)
        self.detector = open_session(self.detector_path, threads, SegmenterError, spin=False)
        self.landmarks = open_session(self.landmarks_path, threads, SegmenterError, spin=False)
        self.anchors = ssd_anchors()

    # ----------------------------------------------------------------- detection
    def detect(self, rgb: np.ndarray, prefer_xyxy=None):
        """-> (score, box [4] normalised xyxy, keypoints [4, 2] normalised) of the best person, or None. With
        ``prefer_xyxy`` (a box in photo px: the person a request's mask shows), the detection that overlaps it
        most (IoU at least PREFER_MIN_IOU) instead of the most confident one."""
        h, w = rgb.shape[:2]
        side = max(w, h)
        pad_x, pad_y = (1 - w / side) / 2, (1 - h / side) / 2
        tensor = Region(w / 2, h / 2, side, side, 0.0).warp(rgb, DETECTOR_PX, cv2.BORDER_CONSTANT)
        x = tensor.astype(np.float32) * (2.0 / 255.0) - 1.0
        raw_boxes, raw_scores = self.detector.run(None, {"input": x[None]})
        raw, scores = raw_boxes[0], _sigmoid(np.clip(raw_scores[0, :, 0], -100, 100))
        keep = np.nonzero(scores >= MIN_DETECTION_SCORE)[0]
        if not len(keep):
            return None
        a = self.anchors[keep]
        r = raw[keep] / DETECTOR_PX
        cx, cy = r[:, 0] + a[:, 0], r[:, 1] + a[:, 1]
        bw, bh = r[:, 2], r[:, 3]
        boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1)
        kps = r[:, 4:12].reshape(-1, 4, 2) + a[:, None, :]
        s = scores[keep]
        top = int(np.argmax(s))
        sx, sy = 1 - 2 * pad_x, 1 - 2 * pad_y
        if prefer_xyxy is not None:  # the preferred box in the detector's letterboxed square
            px0, py0, px1, py1 = (float(v) for v in prefer_xyxy)
            want = np.array([px0 / w * sx + pad_x, py0 / h * sy + pad_y, px1 / w * sx + pad_x, py1 / h * sy + pad_y])
            overlap = _iou(want, boxes)
            top = int(np.argmax(overlap + 1e-6 * s))
            if overlap[top] < PREFER_MIN_IOU:
                return None
        iou = _iou(boxes[top], boxes)
        cand = iou > NMS_IOU
        wts = s[cand][:, None]
        box = (boxes[cand] * wts).sum(0) / wts.sum()
        kp = (kps[cand] * wts[:, :, None]).sum(0) / wts.sum()
        # letterbox removal
        box = np.array([(box[0] - pad_x) / sx, (box[1] - pad_y) / sy, (box[2] - pad_x) / sx, (box[3] - pad_y) / sy])
        kp = np.stack([(kp[:, 0] - pad_x) / sx, (kp[:, 1] - pad_y) / sy], 1)
        return float(s[top]), box, kp

    @staticmethod
    def region_from_keypoints(kp: np.ndarray, w: int, h: int) -> Region:
        """MediaPipe's AlignmentPointsRects + RectTransformation, in float32 as its C++ does."""
        f = np.float32
        kp = kp.astype(f)
        x0, y0, x1, y1 = kp[0, 0] * f(w), kp[0, 1] * f(h), kp[1, 0] * f(w), kp[1, 1] * f(h)
        side = f(np.sqrt((x1 - x0) * (x1 - x0) + (y1 - y0) * (y1 - y0)) * 2.0)
        nx, ny, nw, nh = x0 / f(w), y0 / f(h), side / f(w), side / f(h)
        target = f(math.pi * 90 / 180)
        rot = f(target - np.arctan2(-(y1 - y0), x1 - x0))
        rot = f(rot - f(2 * math.pi) * np.floor((rot + f(math.pi)) / f(2 * math.pi)))
        long_side = max(nw * f(w), nh * f(h))  # square on the long side, then scale
        nw, nh = f(long_side / f(w)) * f(ROI_SCALE), f(long_side / f(h)) * f(ROI_SCALE)
        return Region(float(nx * f(w)), float(ny * f(h)), float(nw * f(w)), float(nh * f(h)), float(rot))

    # ----------------------------------------------------------------- landmarks
    def run(self, rgb: np.ndarray, prefer_xyxy=None) -> PersonResult | None:
        """The person in an RGB uint8 photo, or None when the detector or the landmark model finds none;
        ``prefer_xyxy``: the person in that box (``detect``)."""
        h, w = rgb.shape[:2]
        det = self.detect(rgb, prefer_xyxy)
        if det is None:
            return None
        score, box, kp = det
        return self.landmarks_in(rgb, self.region_from_keypoints(kp, w, h), score, box)

    def run_in_box(self, rgb: np.ndarray, xyxy) -> PersonResult | None:
        """The landmark model on the region of a person's box (photo px; upright, squared and expanded as
        MediaPipe's region is), without the detector: for a person the detector cannot see (its detector
        keys on the face: a person seen from behind). None where the landmark model finds nobody there."""
        x0, y0, x1, y1 = (float(v) for v in xyxy)
        side = max(x1 - x0, y1 - y0) * ROI_SCALE
        h, w = rgb.shape[:2]
        box = np.array([x0 / w, y0 / h, x1 / w, y1 / h])
        # (re-running it on the region its own alignment points give, as MediaPipe tracks a person from frame to
        # frame, was tried: on the real photo of a man seen from behind the human IoU fell 0.747 -> 0.720)
        return self.landmarks_in(rgb, Region((x0 + x1) / 2, (y0 + y1) / 2, side, side, 0.0), 0.0, box)

    def landmarks_in(self, rgb: np.ndarray, region: Region, score: float, box) -> PersonResult | None:
        """The landmark model on ``region`` of the photo (``box``: the detection, normalised xyxy)."""
        h, w = rgb.shape[:2]
        tensor = region.warp(rgb, LANDMARK_PX, LANDMARK_BORDER).astype(np.float32) / 255.0
        outs = self.landmarks.run(None, {"input": tensor[None]})
        raw_lm, flag, seg, heat, world = (o[0] for o in outs)
        presence = float(flag.reshape(-1)[0])  # the network's last op is already a sigmoid
        if presence < MIN_POSE_PRESENCE:
            return None
        lm = raw_lm.reshape(39, 5)
        u, v = lm[:, 0] / LANDMARK_PX, lm[:, 1] / LANDMARK_PX
        u, v = refine_from_heatmap(u, v, heat)
        z = lm[:, 2] / LANDMARK_PX
        m = region.to_photo_matrix(w, h)
        xs = (m[0, 0] * u + m[0, 1] * v + m[0, 2]) * w
        ys = (m[1, 0] * u + m[1, 1] * v + m[1, 2]) * h
        c, s = math.cos(region.rotation), math.sin(region.rotation)
        wl = world.reshape(39, 3)
        world_rot = np.stack([c * wl[:, 0] - s * wl[:, 1], s * wl[:, 0] + c * wl[:, 1], wl[:, 2]], 1)
        mask_prob = self._mask_to_photo(_sigmoid(seg[..., 0]).astype(np.float32), m, w, h)
        n = NUM_LANDMARKS
        return PersonResult(
            score=score, presence=presence, box_xyxy=box * [w, h, w, h], region=region,
            landmarks_px=np.stack([xs, ys, z * region.w], 1)[:n].astype(np.float32),
            visibility=_sigmoid(lm[:n, 3]).astype(np.float32), landmark_presence=_sigmoid(lm[:n, 4]).astype(np.float32),
            world_m=world_rot[:n].astype(np.float32), mask_prob=mask_prob)

    @staticmethod
    def _mask_to_photo(mask: np.ndarray, to_photo: np.ndarray, w: int, h: int) -> np.ndarray:
        """Region mask -> photo, as MediaPipe's WarpAffine with the inverse of the region matrix."""
        inv = np.linalg.inv(to_photo.astype(np.float32)).astype(np.float32)
        scale_src = np.diag([mask.shape[1], mask.shape[0], 1]).astype(np.float32)
        norm_dst = np.diag([1.0 / w, 1.0 / h, 1]).astype(np.float32)
        a = (scale_src @ inv @ norm_dst)[:2]
        return cv2.warpAffine(mask, a, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def refine_from_heatmap(u: np.ndarray, v: np.ndarray, heat: np.ndarray):
    """MediaPipe's RefineLandmarksFromHeatmap: in a 7x7 window of each landmark's heatmap (sigmoid),
    the confidence-weighted mean cell replaces x, y when the window's peak reaches 0.5."""
    hh, hw, nl = heat.shape
    u, v = u.copy(), v.copy()
    off = (HEATMAP_KERNEL - 1) // 2
    for i in range(nl):
        col, row = int(u[i] * hw), int(v[i] * hh)  # truncation toward zero, as the C++ int cast
        if not (0 <= col < hw and 0 <= row < hh):
            continue
        r0, r1 = max(0, row - off), min(hh, row + off + 1)
        c0, c1 = max(0, col - off), min(hw, col + off + 1)
        conf = _sigmoid(heat[r0:r1, c0:c1, i].astype(np.float32))
        total = conf.sum()
        if conf.max() >= HEATMAP_MIN_CONFIDENCE and total > 0:
            rr, cc = np.mgrid[r0:r1, c0:c1]
            u[i] = (cc * conf).sum() / hw / total
            v[i] = (rr * conf).sum() / hh / total
    return u, v


def _iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    ix = np.clip(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0, None)
    iy = np.clip(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0, None)
    inter = ix * iy
    area = (box[2] - box[0]) * (box[3] - box[1]) + (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return inter / np.maximum(area - inter, 1e-12)
