"""A small CPU rasteriser (painter's algorithm into a face-id buffer) for synthetic
scenes and for overlays of the reconstruction on a photo. numpy + OpenCV, no torch."""
from __future__ import annotations

import cv2
import numpy as np


class Rasteriser:
    """Painter's algorithm into a face-id buffer (cv2.fillConvexPoly), then shading."""

    def __init__(self, w: int, h: int):
        self.w, self.h = w, h

    def render(self, verts_cam, faces, face_colors, K, light: dict | None = None):
        """-> (face id per pixel, -1 where empty; shaded colour per face). ``light``: direction
        (towards the scene, camera frame), ambient share, intensity, RGB colour gains."""
        z = verts_cam[:, 2]
        uv = verts_cam[:, :2] / z[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        tri = verts_cam[faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        centre = tri.mean(1)
        facing = (n * centre).sum(1) < 0  # towards the camera
        ok = facing & (tri[:, :, 2].min(1) > 0.05)
        idx = np.nonzero(ok)[0]
        idx = idx[np.argsort(-centre[idx, 2])]  # far to near
        fid = np.full((self.h, self.w), -1, np.int32)
        pts = np.round(uv[faces[idx]] * 4).astype(np.int32)  # 2 bits of sub-pixel precision
        for k, f in enumerate(idx):
            cv2.fillConvexPoly(fid, pts[k], int(f), lineType=cv2.LINE_8, shift=2)
        nn = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        lt = dict({"direction": np.array([0.3, -0.6, -0.75]), "ambient": 0.35, "intensity": 1.0,
                   "colour": np.ones(3)}, **(light or {}))
        d = np.asarray(lt["direction"], np.float64)
        d = d / np.linalg.norm(d)
        shade = (lt["ambient"] + (1 - lt["ambient"]) * np.clip(-(nn @ d), 0, 1)) * lt["intensity"]
        col = np.clip(face_colors * shade[:, None] * np.asarray(lt["colour"])[None], 0, 255)
        return fid, col


def overlay(image: np.ndarray, meshes, focal, principal, alpha: float = 0.6) -> np.ndarray:
    """Draw camera-frame meshes [(vertices, faces, rgb), ...] over an RGB photo."""
    h, w = image.shape[:2]
    k = np.array([[focal[0], 0, principal[0]], [0, focal[1], principal[1]], [0, 0, 1.0]])
    verts, faces, cols, off = [], [], [], 0
    for v, f, rgb in meshes:
        verts.append(np.asarray(v, np.float64))
        faces.append(np.asarray(f) + off)
        cols.append(np.tile(np.asarray(rgb, np.float64), (len(f), 1)))
        off += len(v)
    fid, col = Rasteriser(w, h).render(np.concatenate(verts), np.concatenate(faces), np.concatenate(cols), k)
    out = image.astype(np.float64).copy()
    drawn = fid >= 0
    out[drawn] = (1 - alpha) * out[drawn] + alpha * col[fid[drawn]]
    return np.clip(out, 0, 255).astype(np.uint8)
