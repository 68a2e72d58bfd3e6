"""The JSON answer of /v1/reconstruct as pydantic models: its OpenAPI schema (a generated client
can trust it; schemathesis checks real answers against it in the test suite). The answer itself
is built once, by ``Result.to_answer`` (hoitg/core/answer/results.py); /v1 and /v2 send it through
``Answer`` (tests/test_regression.py checks that every key it writes is declared here)."""
from __future__ import annotations

from typing import Optional

from pydantic import BaseModel, ConfigDict, Field

Vec3 = list[float]
Mat3 = list[list[float]]


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


class ObjectPose(_Open):
    rotation: Mat3 = Field(description="R, 3x3: v_camera = R v_template + T (OpenCV camera frame)")
    translation: Vec3 = Field(description="T, metres, camera frame")


class ObjectAnswer(ObjectPose):
    name: str
    id: int
    network: Optional[ObjectPose] = Field(None, description="the network's own R, T before the refinement")
    vertices: Optional[list[Vec3]] = Field(None, description="with include=vertices: the placed template, camera frame")


class HumanAnswer(_Open):
    vertex_count: int
    joints: list[Vec3] = Field(description="the 73 joints (52 SMPL-H + 21 keypoints), camera frame, metres")
    refine_translation_m: Optional[Vec3] = None
    pose_source: Optional[str] = Field(None, description="network | landmarks (the pose stage's fit)")
    landmark_error_px: Optional[float] = Field(None, description="mean reprojection error of the returned pose "
                                                                 "to the landmarks used")
    vertices: Optional[list[Vec3]] = Field(None, description="with include=vertices: the human mesh, camera frame")


class CameraAnswer(_Open):
    focal_px: list[float]
    principal_px: list[float]
    image_size: list[int] = Field(description="[w, h] of the photo (upright)")
    source: str = Field(description="virtual (the crop's camera) | request | exif")
    why: str
    moved_from_virtual_m: Optional[Vec3] = None


class MasksAnswer(_Open):
    source: str = Field(description="given | instances | person_model | grabcut | bundled_segmenter | external "
                                    "| none, or two joined by '+'")
    human: Optional[str] = None
    object: Optional[str] = None
    confidence: Optional[dict[str, Optional[float]]] = None
    segment_ms: Optional[float] = None
    work_scale: Optional[int] = Field(None, description="the photo was worked at 1/work_scale of its size (a large "
                                      "photo: docs/SERVICE.md, 'Large photos'); the answer's pixel quantities are "
                                      "the photo's")
    human_png: Optional[str] = Field(None, description="with return_masks: base64 PNG")
    object_png: Optional[str] = None


class ModelInfo(_Open):
    name: str
    version: str
    config: Optional[str] = None
    body: str
    precision: Optional[str] = None
    trained: bool


class Agreement(_Open):
    human_mask_iou: Optional[float] = None
    object_mask_iou: Optional[float] = None


class Answer(_Open):
    """The reconstruction (docs/SERVICE.md, "The JSON answer")."""
    object: ObjectAnswer
    human: HumanAnswer
    camera: CameraAnswer
    masks: MasksAnswer
    crop_box_px: list[float] = Field(description="[x0, y0, side] of the square crop, photo px")
    model: ModelInfo
    warnings: list[str]
    person: Optional[dict] = Field(None, description="the person model's 33 landmarks (photo px) and world landmarks")
    refine: Optional[dict] = None
    agreement: Optional[Agreement] = None
    agreement_network: Optional[Agreement] = None
    timings_ms: dict[str, float]
    glb_base64: Optional[str] = Field(None, description="with include=glb")

    model_config = ConfigDict(extra="allow", json_schema_extra={"examples": [{
        "object": {"name": "chairblack", "id": 7, "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                   "translation": [0.21, 0.05, 3.1]},
        "human": {"vertex_count": 13718, "joints": [[0.0, 0.0, 3.0]], "pose_source": "network"},
        "camera": {"focal_px": [1500.0, 1500.0], "principal_px": [960.0, 540.0], "image_size": [1920, 1080],
                   "source": "request", "why": "focal_px sent with the request; principal point at the photo's centre"},
        "masks": {"source": "given", "human": "given", "object": "given"},
        "crop_box_px": [660.0, 210.0, 780.0],
        "model": {"name": "default", "version": "0.1.0", "config": "lite", "body": "anny", "precision": "fp16w",
                  "trained": True},
        "warnings": [], "timings_ms": {"total": 160.0}}]})


class Health(_Open):
    status: str = Field(description="alive")


class Ready(_Open):
    status: str = Field(description="ready")
    model: ModelInfo
    queue_depth: int
    runtime: dict = Field(description="the inference runtime chosen at start-up: chosen, why, tolerance_mm, table")
    segmenters: list[str]
    person_model: Optional[dict] = None


class Live(_Open):
    live: bool


class ReadyFlag(_Open):
    ready: bool


class ServerMeta(_Open):
    name: str
    version: str
    extensions: list[str]


class OipTensor(_Open):
    name: str
    datatype: str
    shape: list[int]


class OipModel(_Open):
    name: str
    versions: list[str]
    platform: str
    inputs: list[OipTensor]
    outputs: list[OipTensor]
    parameters: dict


class ModelEntry(_Open):
    name: str
    versions: list[str]
    platform: str
    ready: bool


class ModelList(_Open):
    models: list[ModelEntry]


class ModelReady(_Open):
    name: str
    ready: bool


class Mesh(_Open):
    name: str
    vertices: list[Vec3]
    faces: list[list[int]]


class BodyFaces(_Open):
    body: str
    vertex_count: int
    faces: list[list[int]]
