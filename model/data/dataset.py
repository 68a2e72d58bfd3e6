"""Training samples from a synthetic folder (``hoitg synth``), through the service's own
preprocessing (``hoitg.core.crop.crop``), with the reference's augmentations.

A sample gives the network input (the 5-channel 512 crop), the object id/keypoints/graph,
and the targets of ``losses.HOITGLoss`` except the meshes, which ``targets_from_batch``
computes batched from the ground-truth betas and pose (the folder stores no vertices).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from hoitg.core.bundle.bundle import Preprocessing
from hoitg.core.bundle.catalog import load_catalog
from hoitg.core.common.geometry import axis_angle_to_matrix, matrix_to_rot6d
from hoitg.core.crop.crop import crop_warp, interaction_box, square_crop_box, warp_to_crop

PRE = Preprocessing()  # training prepares crops as the bundle will record them
INPUT_PX = PRE.body_input_px


def list_samples(folder: Path) -> list[Path]:
    folder = Path(folder)
    if not (folder / "samples").is_dir():
        raise FileNotFoundError(f"{folder} is not a synthetic data folder (no samples/); make one with 'hoitg synth'")
    return sorted(p for p in (folder / "samples").glob("*.npz") if not p.name.endswith(".tmp.npz"))


def rz(deg: float) -> np.ndarray:
    return axis_angle_to_matrix(np.array([0, 0, np.radians(deg)]))


class SynthDataset(Dataset):
    """Samples of a ``hoitg synth`` folder; ``augment`` adds scale, shift, rotation and colour."""

    def __init__(self, folder, indices=None, augment: bool = False, catalog_dir=None, seed: int = 0,
                 num_vertices: int = 13718):
        self.num_vertices = num_vertices
        self.files = list_samples(folder)
        if indices is not None:
            self.files = [self.files[i] for i in indices]
        self.augment = augment
        self.catalog = load_catalog(catalog_dir)
        self.kps = self.catalog.keypoints_array()
        self.graphs = self.catalog.graphs_array()
        self.seed = seed
        self.epoch = 0

    def __len__(self):
        return len(self.files)

    def load_raw(self, i: int):
        f = self.files[i]
        base = str(f)[:-4]
        img = cv2.cvtColor(cv2.imread(base + ".jpg"), cv2.COLOR_BGR2RGB)
        hm = cv2.imread(base + "_human.png", cv2.IMREAD_GRAYSCALE) >= PRE.mask_threshold
        om = cv2.imread(base + "_object.png", cv2.IMREAD_GRAYSCALE) >= PRE.mask_threshold
        gt = dict(np.load(f))
        return img, (hm if hm.any() else None), (om if om.any() else None), gt

    def __getitem__(self, i: int) -> dict:
        img, hm, om, gt = self.load_raw(i)
        rng = np.random.default_rng([self.seed, self.epoch, i])
        crop_box = square_crop_box(interaction_box(img.shape, hm, om))
        rot_deg, colour = 0.0, np.ones(3)
        if self.augment:
            scale = rng.uniform(0.85, 1.2)
            shift = rng.uniform(-0.08, 0.08, 2) * crop_box[2]
            side = crop_box[2] * scale
            cx, cy = crop_box[0] + crop_box[2] / 2 + shift[0], crop_box[1] + crop_box[2] / 2 + shift[1]
            crop_box = np.array([cx - side / 2, cy - side / 2, side])
            rot_deg = float(rng.uniform(-30, 30)) if rng.random() < 0.4 else 0.0
            colour = rng.uniform(0.8, 1.2, 3)
        warp = crop_warp(crop_box, rot_deg)
        crop = warp_to_crop(img, hm, om, warp)
        if self.augment:
            crop[:3] = np.clip(crop[:3] * colour[:, None, None].astype(np.float32), 0, 1)
        # the in-plane rotation of the crop is a rotation of the camera-frame 3D about the optical axis
        # (cv2 angles are counter-clockwise on screen: with y down that is -angle about +z)
        r_aug = rz(-rot_deg)
        pose = gt["pose"].astype(np.float64).copy()
        root = r_aug @ axis_angle_to_matrix(pose[0])
        pose_m = axis_angle_to_matrix(pose)
        pose_m[0] = root
        j2d = np.c_[gt["joints_2d"], np.ones(len(gt["joints_2d"]))] @ warp.T  # crop px (512)
        j2d_norm = j2d / 2 / INPUT_PX - 0.5
        hb = gt["hand_boxes"].reshape(2, 2, 2)
        corners = np.stack([hb[:, 0], np.stack([hb[:, 1, 0], hb[:, 0, 1]], -1), hb[:, 1],
                            np.stack([hb[:, 0, 0], hb[:, 1, 1]], -1)], 1)  # [2,4,2]
        cw = (np.c_[corners.reshape(-1, 2), np.ones(8)] @ warp.T).reshape(2, 4, 2) / 2  # px256
        hand_boxes = np.concatenate([cw.min(1), cw.max(1)], -1)
        pelvis = gt["pelvis_cam"].astype(np.float64)
        oid = int(gt["object_id"])
        return {
            "image": torch.from_numpy(crop),
            "object_id": torch.tensor(oid),
            "object_keypoints": torch.from_numpy(self.kps[oid]),
            "object_adjacency": torch.from_numpy(self.graphs[oid]),
            "betas": torch.from_numpy(gt["betas"].astype(np.float32)),
            "pose_matrix": torch.from_numpy(pose_m.astype(np.float32)),
            "pose6d": torch.from_numpy(matrix_to_rot6d(pose_m).astype(np.float32)),
            "joints_2d": torch.from_numpy(j2d_norm.astype(np.float32)),
            "object_rotation": torch.from_numpy((r_aug @ gt["object_rotation"]).astype(np.float32)),
            "object_translation": torch.from_numpy((r_aug @ (gt["object_translation"] - pelvis)).astype(np.float32)),
            "hand_boxes_px256": torch.from_numpy(hand_boxes.astype(np.float32)),
            "contacts": torch.from_numpy(np.unpackbits(gt["contacts"], count=self.num_vertices).astype(bool)),
            "index": torch.tensor(i),
        }


def targets_from_batch(body, batch: dict) -> dict:
    """Add ground-truth meshes (pelvis-relative, camera axes) computed by the body model."""
    with torch.no_grad():
        out = body(batch["betas"], batch["pose_matrix"])
    t = {k: v for k, v in batch.items() if k not in ("image",)}
    t["vertices"], t["joints"] = out["vertices"], out["joints"]
    return t
