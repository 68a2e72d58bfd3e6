"""Network outputs -> the typed answer (:class:`Result`): meshes, R, T and joints in the photo's camera frame,
the camera, the mask facts, what the fits did; its JSON (``Result.to_answer``, the one place the answer's
dict is assembled) and its GLB (two named meshes, ``human`` and ``object``)."""
from __future__ import annotations

import base64
from dataclasses import dataclass, field

import numpy as np
import trimesh


def to_camera_frame(out: dict, template_vertices: np.ndarray):
    """Pelvis-relative outputs + camera translation -> camera-frame meshes, R and T.

    v_cam = R @ v_template + T for the object; the human is its vertices + t.
    """
    t = np.asarray(out["camera_translation"], np.float64)
    rot = np.asarray(out["object_rotation"], np.float64)
    trans = np.asarray(out["object_translation"], np.float64) + t
    human = np.asarray(out["human_vertices"], np.float64) + t
    obj = template_vertices @ rot.T + trans
    joints = np.asarray(out["human_joints"], np.float64) + t
    return human, joints, obj, rot, trans


VIRTUAL_WHY = ("no intrinsics were given and the photo has no EXIF focal length: the crop's virtual camera "
               "(focal 1000 px at the network's 256 px input), in which depths are not the photo camera's")


@dataclass
class Camera:
    """The answer's pinhole camera (photo px): the crop's virtual one, or the photo's real one."""

    focal_px: list
    principal_px: list
    image_size: list  # [w, h], upright
    source: str = "virtual"  # virtual | request | exif
    why: str = VIRTUAL_WHY
    moved_from_virtual_m: list | None = None  # where a real camera moved the answer from the virtual one

    def to_json(self) -> dict:
        out = {"focal_px": [float(v) for v in self.focal_px], "principal_px": [float(v) for v in self.principal_px],
               "image_size": list(self.image_size), "source": self.source, "why": self.why}
        if self.moved_from_virtual_m is not None:
            out["moved_from_virtual_m"] = [round(float(v), 5) for v in self.moved_from_virtual_m]
        return out


@dataclass
class NetworkPose:
    """The network's body parameters, which the refinement's pose stage starts from; ``body`` is the bundle's
    numpy body (None with ``why`` where it cannot be posed)."""

    body: object
    why: str | None
    betas: np.ndarray
    pose6d: np.ndarray


@dataclass
class Result:
    """One reconstruction in the photo's camera frame: typed fields, which the fits read and write; the JSON
    answer is built from them once, by :meth:`to_answer`."""

    object_name: str
    object_id: int
    rotation: np.ndarray  # R, 3x3: v_camera = R v_template + T
    translation: np.ndarray  # T, m
    joints: np.ndarray  # [73, 3], m
    human_vertices: np.ndarray
    human_faces: np.ndarray
    object_vertices: np.ndarray
    object_faces: np.ndarray
    object_template_vertices: np.ndarray
    camera: Camera
    masks: dict  # the mask facts: source, per-mask source, confidence, segment_ms
    crop_box: np.ndarray  # [x0, y0, side], photo px
    model: dict
    warnings: list = field(default_factory=list)
    person: dict | None = None  # the person model's landmarks
    network_pose: NetworkPose | None = None
    # what the refinement adds (hoitg.core.fit.refine.refine_result)
    network_object: tuple | None = None  # the network's (R, T) before the fits
    refine: dict | None = None  # the refinement's report
    agreement: dict | None = None
    agreement_network: dict | None = None
    human_fit: dict = field(default_factory=dict)  # refine_translation_m, pose_source, landmark_error_px
    timings_ms: dict = field(default_factory=dict)
    object_front: np.ndarray | None = None  # the template's "front" where its catalog declares one (the facing prior)

    def to_answer(self, vertices: bool = False, masks_png: dict | None = None, timings_ms: dict | None = None,
                  glb_base64: str | None = None) -> dict:
        """The JSON answer (docs/SERVICE.md, "The JSON answer"; its pydantic model is
        hoitg.service.schemas.Answer). ``vertices``: both meshes' vertices too; ``masks_png``: the masks as
        base64 PNGs (``human_png``, ``object_png``); ``timings_ms``: the request's stage times, which replace
        the Result's own."""
        obj = {"name": self.object_name, "id": int(self.object_id), "rotation": np.asarray(self.rotation).tolist(),
               "translation": np.asarray(self.translation).tolist()}
        if self.network_object is not None:
            obj["network"] = {"rotation": np.asarray(self.network_object[0]).tolist(),
                              "translation": np.asarray(self.network_object[1]).tolist()}
        human = {"vertex_count": int(self.human_vertices.shape[0]), "joints": np.asarray(self.joints).tolist(),
                 **self.human_fit}
        if vertices:
            human["vertices"] = np.round(self.human_vertices, 5).tolist()
            obj["vertices"] = np.round(self.object_vertices, 5).tolist()
        answer = {"object": obj, "human": human, "camera": self.camera.to_json(),
                  "masks": dict(self.masks, **(masks_png or {})), "crop_box_px": [float(v) for v in self.crop_box],
                  "model": self.model, "warnings": list(self.warnings)}
        if self.person is not None:
            answer["person"] = self.person
        for key in ("refine", "agreement", "agreement_network"):
            if getattr(self, key) is not None:
                answer[key] = getattr(self, key)
        answer["timings_ms"] = dict(self.timings_ms if timings_ms is None else timings_ms)
        if glb_base64 is not None:
            answer["glb_base64"] = glb_base64
        return answer

    def to_photo_pixels(self, ws) -> None:
        """An answer worked on the photo reduced by ``ws.k`` (``hoitg.core.decode.work_scale``) -> the photo's
        pixels, in place: the camera, the crop box, the person's landmarks and box, the landmark and silhouette
        errors. The 3D answer is the same in either: the camera's focal length scales with the pixels."""
        if ws is None or ws.k == 1:
            return
        k, pt = ws.k, (lambda xy: [float(v) for v in ws.to_photo(xy)])  # noqa: E731
        cam = self.camera
        cam.focal_px, cam.principal_px = [float(f) * k for f in cam.focal_px], pt(cam.principal_px)
        cam.image_size = [int(ws.photo_hw[1]), int(ws.photo_hw[0])]
        self.crop_box = np.concatenate([ws.to_photo(self.crop_box[:2]), [self.crop_box[2] * k]])
        if self.person is not None:
            lm = self.person["landmarks_px"]
            self.person = dict(self.person, box_xyxy=pt(self.person["box_xyxy"][:2]) + pt(self.person["box_xyxy"][2:]),
                               landmarks_px=[[*(round(v, 2) for v in pt((x, y))), vis] for x, y, vis in lm])
        times = lambda v: None if v is None else round(float(v) * k, 2)  # noqa: E731
        if self.human_fit.get("landmark_error_px") is not None:
            self.human_fit["landmark_error_px"] = times(self.human_fit["landmark_error_px"])
        stage = (self.refine or {}).get("pose_stage")
        if stage:
            stage = self.refine["pose_stage"] = dict(stage)
            if stage.get("landmark_error_px"):
                stage["landmark_error_px"] = {n: times(v) for n, v in stage["landmark_error_px"].items()}
            if stage.get("terms"):
                stage["terms"] = {n: [times(v) for v in pair] for n, pair in stage["terms"].items()}

    def glb(self) -> bytes:
        return make_glb(self.human_vertices, self.human_faces, self.object_vertices, self.object_faces,
                        {"object_rotation": np.asarray(self.rotation).tolist(),
                         "object_translation": np.asarray(self.translation).tolist(),
                         "camera": self.camera.to_json(), "object": self.object_name})


def model_info(bundle) -> dict:
    from hoitg import __version__

    spec = bundle.spec
    return {"name": bundle.name, "version": bundle.manifest.get("version", __version__), "config": spec.config,
            "body": spec.body.model, "precision": spec.precision, "trained": bundle.trained}


def into_camera(pelvis, focal_v, principal_v, focal_r, principal_r) -> np.ndarray:
    """The translation that moves an answer from the crop's virtual camera into a real one: the
    pelvis keeps its pixel and its apparent size (depth scaled by the focal lengths' ratio); the
    meshes move rigidly, so the person's and the object's shapes and their relative placement (in
    metres, as the network predicted them) are kept."""
    p = np.asarray(pelvis, np.float64)
    fv, cv_ = np.asarray(focal_v, np.float64), np.asarray(principal_v, np.float64)
    fr, cr = np.asarray(focal_r, np.float64), np.asarray(principal_r, np.float64)
    u = p[:2] / p[2] * fv + cv_
    z = p[2] * float(np.mean(fr / fv))
    return np.array([(u[0] - cr[0]) * z / fr[0], (u[1] - cr[1]) * z / fr[1], z]) - p


# the mask-info keys that are not the answer's ``masks`` facts (they have their own places, or none)
NOT_MASK_FACTS = ("warnings", "person", "keypoints", "camera", "object_box")


def build_result(bundle, prep, out: dict, object_id: int, mask_info: dict) -> Result:
    """Network outputs of one image + its crop -> the typed answer (the service's and the batch CLI's)."""
    template = bundle.catalog.objects[object_id]
    human_v, joints, obj_v, rot, trans = to_camera_frame(out, template.vertices)
    cam = bundle.spec.camera
    focal, principal = prep.intrinsics(cam["focal_px_at_body_input"], cam["body_input_px"])
    camera = Camera([float(f) for f in focal], [float(c) for c in principal], list(prep.image_size))
    real = mask_info.get("camera")
    if real is not None:
        delta = into_camera(joints[0], focal, principal, real["focal_px"], real["principal_px"])
        human_v, joints, obj_v, trans = human_v + delta, joints + delta, obj_v + delta, trans + delta
        camera = Camera([float(v) for v in real["focal_px"]], [float(v) for v in real["principal_px"]],
                        list(prep.image_size), real["source"], real["why"], [float(v) for v in delta])
    network_pose = None
    if "betas" in out and "pose6d" in out:
        body, why = bundle.pose_body
        network_pose = NetworkPose(body, why, np.asarray(out["betas"], np.float64), np.asarray(out["pose6d"], np.float64))
    return Result(template.name, int(object_id), rot, trans, joints, human_v, bundle.faces, obj_v, template.faces,
                  template.vertices, camera, {k: v for k, v in mask_info.items() if k not in NOT_MASK_FACTS},
                  np.asarray(prep.crop_box, np.float64), model_info(bundle), list(mask_info.get("warnings", [])),
                  mask_info.get("person"), network_pose, object_front=template.front)


# glTF's frame: +Y up, +Z toward the viewer, a camera looking down -Z. The answer's OpenCV camera frame
# (x right, y down, z forward) turned 180 degrees about X: (x, y, z)_gltf = (x, -y, -z)_opencv.
GLTF_FROM_OPENCV = np.array([1.0, -1.0, -1.0])
COLOURS = {"human": (0.35, 0.55, 0.9, 1.0), "object": (0.9, 0.55, 0.24, 1.0)}
FRAME_NOTE = ("glTF: +Y up, metres, the photo's camera at the origin looking down -Z (node 'camera'). This is the "
              "JSON answer's OpenCV camera frame (x right, y down, z forward) turned 180 degrees about X: "
              "(x, y, z)_gltf = (x, -y, -z)_opencv. object_rotation/object_translation are the JSON's, in the OpenCV "
              "frame: p_opencv = R p_template + T; in this file: p_gltf = F R p_template + F T, F = diag(1, -1, -1)")


def gltf_camera(cam: dict) -> dict:
    """The answer's pinhole camera as a glTF perspective camera. glTF has no principal point, so its
    ``extras`` carry it with the photo's size and the two usual ways to apply it (docs/CONVENTIONS.md):
    three.js' ``camera.setViewOffset(*three_js_view_offset)`` and Blender's ``shift_x``/``shift_y``
    (sensor fit AUTO: in units of the photo's larger side). Without them the view is centred on the photo,
    and the meshes sit beside the person by the principal point's distance from the centre."""
    w, h = (float(v) for v in cam["image_size"])
    fx, fy = (float(v) for v in cam["focal_px"])
    cx, cy = (float(v) for v in (cam.get("principal_px") or (w / 2, h / 2)))
    side = max(w, h)
    # pixel coordinates are OpenCV's (0, 0 the centre of the top-left pixel); a renderer's window runs from the
    # pixel's corner, hence the half pixel
    ox, oy = w / 2 - (cx + 0.5), h / 2 - (cy + 0.5)
    return {"type": "perspective", "name": "photo",
            "perspective": {"yfov": float(2 * np.arctan(h / (2 * fy))), "aspectRatio": (w / fx) / (h / fy),
                            "znear": 0.01},
            "extras": {"focal_px": [fx, fy], "principal_px": [cx, cy], "image_size": [w, h],
                       "three_js_view_offset": [w, h, ox, oy, w, h],
                       "blender": {"sensor_fit": "AUTO", "lens_unit": "FOV", "angle": float(2 * np.arctan(side / (2 * (fx if w >= h else fy)))),
                                   "shift_x": ox / side, "shift_y": -oy / side,
                                   "resolution": [int(round(w)), int(round(h))]}}}


def make_glb(human_v, human_f, obj_v, obj_f, extras: dict) -> bytes:
    """Both meshes in glTF's frame, with vertex normals, one plain material each, and a perspective
    camera node matching the answer's intrinsics (``extras["camera"]``)."""
    from trimesh.visual.material import PBRMaterial
    from trimesh.visual.texture import TextureVisuals

    scene = trimesh.Scene()
    for name, v, f in (("human", human_v, human_f), ("object", obj_v, obj_f)):
        mat = PBRMaterial(name=name, baseColorFactor=COLOURS[name], metallicFactor=0.0, roughnessFactor=0.8)
        mesh = trimesh.Trimesh(np.asarray(v, np.float64) * GLTF_FROM_OPENCV, f, process=False,
                               visual=TextureVisuals(material=mat))
        scene.add_geometry(mesh, node_name=name, geom_name=name)
    cam = extras.get("camera") or {}

    def put_extras(tree):
        tree["extras"] = extras  # top-level glTF extras: R, T, intrinsics
        tree["scenes"][0]["extras"] = extras
        tree.setdefault("asset", {})["extras"] = {"frame": FRAME_NOTE, "units": "metres"}
        if cam.get("focal_px") and cam.get("image_size"):
            tree["cameras"] = [gltf_camera(cam)]
            tree["nodes"].append({"name": "camera", "camera": 0})
            tree["scenes"][0]["nodes"].append(len(tree["nodes"]) - 1)

    return trimesh.exchange.gltf.export_glb(scene, include_normals=True, tree_postprocessor=put_extras)


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def mask_png(mask: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", mask.astype(np.uint8) * 255)
    return buf.tobytes()


__all__ = ["Camera", "NetworkPose", "Result", "build_result", "to_camera_frame", "make_glb", "b64", "mask_png"]
