"""Network outputs -> the answer: meshes and R, T in the original image's camera frame,
the JSON body and the GLB (two named meshes, ``human`` and ``object``)."""
from __future__ import annotations

import base64
import io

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


def make_glb(human_v, human_f, obj_v, obj_f, extras: dict) -> bytes:
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.Trimesh(human_v, human_f, process=False), node_name="human", geom_name="human")
    scene.add_geometry(trimesh.Trimesh(obj_v, obj_f, process=False), node_name="object", geom_name="object")

    def put_extras(tree):
        tree["extras"] = extras  # top-level glTF extras: R, T, intrinsics
        tree["scenes"][0]["extras"] = extras

    return trimesh.exchange.gltf.export_glb(scene, tree_postprocessor=put_extras)


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def mask_png(mask: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", mask.astype(np.uint8) * 255)
    return buf.tobytes()


def project(points: np.ndarray, focal, principal) -> np.ndarray:
    return points[:, :2] / points[:, 2:3] * np.asarray(focal) + np.asarray(principal)


__all__ = ["to_camera_frame", "make_glb", "b64", "mask_png", "project", "io"]
