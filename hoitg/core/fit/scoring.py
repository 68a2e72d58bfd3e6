"""Scores of one answer against a photo's masks and the parts that touch the object, computed from the
answer alone as a user would compute them (``hoitg evaluate --photos``, the object fit's tests). Torch-free.

- mesh-vs-mask IoU: each mesh projected with the answer's camera at the photo's full resolution, its
  IoU with its own mask leaving out the other mask's pixels (where either may hide the other);
- contact: each touching part's distance (cm) to the object's surface, from the answer's joints
  (``contact_points``): a hand is its wrist and finger joints (the nearest of them), ``pelvis`` the
  pelvis joint 10 cm down the body (the buttocks), ``back`` the upper spine joint 10 cm behind it,
  ``feet`` the ankles, heels and toes;
- penetration (cm): the deepest object surface point inside the body (inside: behind the body's
  surface at its nearest point, by that point's normal).
"""
from __future__ import annotations

import numpy as np

from hoitg.core.common.joints import JOINT_NAMES
from hoitg.core.common.work_grid import surface_samples

PARTS = ("left_hand", "right_hand", "any_hand", "both_hands", "hands", "pelvis", "back", "feet")
_J = {n: i for i, n in enumerate(JOINT_NAMES)}
HAND_JOINTS = {side: [_J[f"{side}_wrist"]] + [i for i, n in enumerate(JOINT_NAMES)
                                               if n.startswith(side) and any(f in n for f in
                                               ("index", "middle", "pinky", "ring", "thumb"))]
               for side in ("left", "right")}
FOOT_JOINTS = [_J[n] for n in ("left_ankle", "right_ankle", "left_foot", "right_foot", "left_heel", "right_heel",
                               "left_big_toe", "right_big_toe", "left_small_toe", "right_small_toe")]
BODY_OFFSET_M = 0.10


def body_axes(joints: np.ndarray):
    """(up, left, forward) unit vectors of the body from its joints (camera frame)."""
    j = np.asarray(joints, np.float64)
    up = j[_J["neck"]] - j[_J["pelvis"]]
    up /= max(np.linalg.norm(up), 1e-9)
    left = j[_J["left_hip"]] - j[_J["right_hip"]] + j[_J["left_shoulder"]] - j[_J["right_shoulder"]]
    left -= up * (left @ up)
    left /= max(np.linalg.norm(left), 1e-9)
    return up, left, np.cross(left, up)


def contact_points(joints: np.ndarray, part: str) -> list[np.ndarray]:
    """The part's candidate points [k, 3] (the part is as near as the nearest of them), one array per
    body part the name stands for (``both_hands``/``hands``: two, each must touch)."""
    j = np.asarray(joints, np.float64)
    up, _, fwd = body_axes(j)
    if part == "left_hand" or part == "right_hand":
        return [j[HAND_JOINTS[part.split("_")[0]]]]
    if part == "any_hand":
        return [j[HAND_JOINTS["left"] + HAND_JOINTS["right"]]]
    if part in ("both_hands", "hands"):
        return [j[HAND_JOINTS["left"]], j[HAND_JOINTS["right"]]]
    if part == "pelvis":
        return [j[[_J["pelvis"]]] - BODY_OFFSET_M * up]
    if part == "back":
        return [j[[_J["spine2"], _J["spine3"]]] - BODY_OFFSET_M * fwd]
    if part == "feet":
        return [j[FOOT_JOINTS]]
    raise ValueError(f"unknown contact part {part!r}; one of {', '.join(PARTS)}")


def surface_distance(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact distance of points to a triangle mesh's surface."""
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(verts, np.float64), np.asarray(faces), process=False)
    _, d, _ = trimesh.proximity.closest_point(mesh, np.asarray(points, np.float64))
    return d


def contact_cm(joints, obj_v, obj_f, parts) -> dict:
    """{part: distance cm} and their mean as ``contact_cm`` (None without parts)."""
    out = {}
    for part in parts:
        ds = [float(surface_distance(p, obj_v, obj_f).min() * 100) for p in contact_points(joints, part)]
        out[part] = float(np.mean(ds))
    return {"contact_cm_by_part": {k: round(v, 2) for k, v in out.items()},
            "contact_cm": float(np.mean(list(out.values()))) if out else None}


def penetration_cm(human_v, human_f, obj_v, obj_f, n: int = 3000) -> float:
    """The deepest object surface point inside the body, cm (0 when none is). Inside: by ray parity
    where the body's mesh is watertight (the shipped bodies are), else behind the surface at the nearest
    point by that face's normal."""
    import trimesh

    hv = np.asarray(human_v, np.float64)
    pts = surface_samples(np.asarray(obj_v, np.float64), np.asarray(obj_f), n, seed=0)
    lo, hi = hv.min(0) - 0.02, hv.max(0) + 0.02
    p = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
    if not len(p):
        return 0.0
    body = trimesh.Trimesh(hv, np.asarray(human_f), process=False)
    closest, dist, tri = trimesh.proximity.closest_point(body, p)
    if body.is_watertight:
        inside = body.contains(p)
    else:
        inside = ((p - closest) * body.face_normals[tri]).sum(1) < 0
    return float(dist[inside].max() * 100) if inside.any() else 0.0


def project_silhouette(verts, faces, focal, principal, hw) -> np.ndarray:
    """Bool [h, w]: the mesh's projection with the answer's camera at the photo's resolution."""
    from hoitg.core.common.render import Rasteriser

    h, w = hw
    k = np.array([[focal[0], 0, principal[0]], [0, focal[1], principal[1]], [0, 0, 1.0]])
    fid, _ = Rasteriser(w, h).render(np.asarray(verts, np.float64), np.asarray(faces),
                                     np.zeros((len(faces), 3)), k)
    return fid >= 0


def iou_without(sil: np.ndarray, mask: np.ndarray, other: np.ndarray | None) -> float:
    keep = np.ones_like(mask, bool) if other is None else ~other
    union = ((sil | mask) & keep).sum()
    return float(((sil & mask) & keep).sum() / union) if union else 0.0


def score_answer(res, hm: np.ndarray, om: np.ndarray, parts=()) -> dict:
    """A ``hoitg.core.answer.results.Result`` against the photo's masks and touching parts."""
    cam = res.camera
    hw = hm.shape
    joints = np.asarray(res.joints, np.float64)
    sil_h = project_silhouette(res.human_vertices, res.human_faces, cam.focal_px, cam.principal_px, hw)
    sil_o = project_silhouette(res.object_vertices, res.object_faces, cam.focal_px, cam.principal_px, hw)
    out = {"object_mesh_iou": iou_without(sil_o, om, hm), "human_mesh_iou": iou_without(sil_h, hm, om),
           "penetration_cm": penetration_cm(res.human_vertices, res.human_faces, res.object_vertices,
                                            res.object_faces)}
    out.update(contact_cm(joints, res.object_vertices, res.object_faces, parts))
    fit = (res.refine or {}).get("object_fit") or {}
    if fit.get("contact_parts") is not None:
        out["contact_parts_found"] = fit["contact_parts"]
    return out


def case_picture(img: np.ndarray, res, hm: np.ndarray, om: np.ndarray, side_px: int = 480) -> np.ndarray:
    """The meshes' outlines (human blue, object orange) and the masks' (white) over the photo, and a
    side view of both meshes (the camera's depth axis to the right, y down) beside it."""
    import cv2

    cam = res.camera
    out = img.copy()
    for m, col in ((hm, (255, 255, 255)), (om, (255, 255, 255))):
        cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, cs, -1, col, 1)
    for v, f, col in ((res.human_vertices, res.human_faces, (90, 140, 230)),
                      (res.object_vertices, res.object_faces, (230, 140, 60))):
        sil = project_silhouette(v, f, cam.focal_px, cam.principal_px, hm.shape)
        cs, _ = cv2.findContours(sil.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, cs, -1, col, 2)
    scale = side_px / out.shape[0]
    out = cv2.resize(out, (max(1, round(out.shape[1] * scale)), side_px))
    side = np.full((side_px, side_px, 3), 30, np.uint8)
    pts = np.concatenate([res.human_vertices, res.object_vertices])
    zc, yc = np.median(pts[:, 2]), np.median(pts[:, 1])
    span = max(np.ptp(pts[:, 1]), np.ptp(pts[:, 2]), 0.5) * 1.2
    for v, col in ((res.human_vertices, (90, 140, 230)), (res.object_vertices, (230, 140, 60))):
        u = ((v[:, 2] - zc) / span + 0.5) * side_px
        w = ((v[:, 1] - yc) / span + 0.5) * side_px
        ok = (u >= 0) & (u < side_px) & (w >= 0) & (w < side_px)
        side[w[ok].astype(int), u[ok].astype(int)] = col
    cv2.putText(side, "side view: depth ->", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (220, 220, 220), 1)
    return np.concatenate([out, side], 1)
