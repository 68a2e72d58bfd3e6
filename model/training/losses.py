"""The paper's losses: all L1, each weight configurable, each a named term.

``targets`` (pelvis-relative metres, camera axes; 2D in normalised crop units,
x = px256/256 - 0.5, the frame of ``network.project_to_crop``):
    vertices [B,V,3], joints [B,73,3], joints_2d [B,73,2], pose6d [B,52,6], betas [B,10],
    object_rotation [B,3,3], object_translation [B,3], object_keypoints [B,64,3]
    (the template keypoints as given to the network), hand_boxes_px256 [B,2,4] (tight xyxy),
    optional hand_valid [B,2] (0 where a hand is not visible).
"""
from __future__ import annotations

import torch
from torch import nn

from hoitg.model.body.joints import HAND_POSITION_JOINTS, JOINT_NAMES, POSITION_NET_BODY_JOINTS
from hoitg.model.network.geometry import matrix_to_rot6d
from hoitg.model.network.hoi_tg import INPUT_PX, project_to_crop

DEFAULT_WEIGHTS = {
    "vertices_full": 1.0, "vertices_1723": 1.0, "vertices_431": 1.0,
    "init_pose": 1.0, "init_shape": 1.0,
    "init_joints_3d": 1.0, "init_joints_2d": 1.0, "joints_3d": 1.0, "joints_2d": 1.0, "heatmap_joints_2d": 1.0,
    "edge_length": 1.0, "object_vertices": 1.0, "init_object_rotation": 1.0, "init_object_translation": 1.0,
    "hand_boxes": 1.0,
}


def mesh_edges(faces: torch.Tensor) -> torch.Tensor:
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = torch.sort(e, dim=1).values
    return torch.unique(e, dim=0)


class HOITGLoss(nn.Module):
    def __init__(self, net, weights: dict | None = None):
        super().__init__()
        self.weights = dict(DEFAULT_WEIGHTS)
        unknown = set(weights or {}) - set(DEFAULT_WEIGHTS)
        if unknown:
            raise ValueError(f"unknown loss terms {sorted(unknown)}; known: {sorted(DEFAULT_WEIGHTS)}")
        self.weights.update(weights or {})
        self.register_buffer("edges", mesh_edges(net.body.faces))
        self.down_1723, self.down_431 = net.down_1723, net.down_431
        self.position_idx = [JOINT_NAMES.index(n) for n in POSITION_NET_BODY_JOINTS]
        self.hand_idx = [[JOINT_NAMES.index(n.format(side=side)) for n in HAND_POSITION_JOINTS]
                         for side in ("left", "right")]

    def forward(self, out: dict, t: dict) -> dict:
        l1 = lambda a, b: (a - b).abs().mean()  # noqa: E731
        gt_v = t["vertices"]
        gt_1723 = self.down_1723(gt_v)
        gt_431 = self.down_431(gt_1723)
        cam = out["camera_translation"]
        grid = 8.0  # the stride-32 feature grid of the 256 body input
        terms = {
            "vertices_full": l1(out["human_vertices"], gt_v),
            "vertices_1723": l1(out["human_vertices_1723"], gt_1723),
            "vertices_431": l1(out["human_vertices_431"], gt_431),
            "init_pose": l1(out["pose6d"], t["pose6d"]),
            "init_shape": l1(out["betas"], t["betas"]),
            "init_joints_3d": l1(out["init_joints"], t["joints"]),
            "init_joints_2d": l1(project_to_crop(out["init_joints"], cam), t["joints_2d"]),
            "joints_3d": l1(out["human_joints"], t["joints"]),
            "joints_2d": l1(project_to_crop(out["human_joints"], cam), t["joints_2d"]),
        }
        # PositionNet heatmap joints (x, y in grid units) against the 2D joints on the grid
        gt_grid = (t["joints_2d"][:, self.position_idx] + 0.5) * grid
        body_term = l1(out["body_joints_grid"][..., :2], gt_grid)
        # hand PositionNet joints against the 2D joints mapped into each (detached) hand crop
        hand_terms = []
        boxes = out["hand_boxes_px256"].detach()
        hgrid = out["hand_grid_size"]
        for h in range(2):
            px = (t["joints_2d"][:, self.hand_idx[h]] + 0.5) * INPUT_PX  # [B,20,2] px256
            x1y1, x2y2 = boxes[:, h, None, :2], boxes[:, h, None, 2:]
            gt_h = (px - x1y1) / (x2y2 - x1y1).clamp(min=1e-3) * hgrid
            # joints outside the crop are truncated: not supervised (as Hand4Whole)
            inside = ((gt_h >= 0) & (gt_h <= hgrid)).all(-1, keepdim=True).float()
            err = (out["hand_joints_grid"][:, h, :, :2] - gt_h).abs() * inside
            hand_terms.append(err.sum() / (inside.sum() * 2).clamp(min=1.0))
        terms["heatmap_joints_2d"] = body_term + 0.5 * (hand_terms[0] + hand_terms[1])
        # edge lengths of the full mesh
        e = self.edges
        len_p = (out["human_vertices"][:, e[:, 0]] - out["human_vertices"][:, e[:, 1]]).norm(dim=-1)
        len_g = (gt_v[:, e[:, 0]] - gt_v[:, e[:, 1]]).norm(dim=-1)
        terms["edge_length"] = l1(len_p, len_g)
        # object: template points posed by the prediction vs the ground truth
        kps = t["object_keypoints"]
        gt_obj = kps @ t["object_rotation"].transpose(1, 2) + t["object_translation"][:, None]
        pred_obj = kps @ out["object_rotation"].transpose(1, 2) + out["object_translation"][:, None]
        terms["object_vertices"] = 0.5 * (l1(pred_obj, gt_obj) + l1(out["object_keypoints_refined"], gt_obj))
        terms["init_object_rotation"] = l1(matrix_to_rot6d(out["object_rotation_init"]), matrix_to_rot6d(t["object_rotation"]))
        terms["init_object_translation"] = l1(out["object_translation_init"], t["object_translation"])
        # hand boxes: centre and size in grid units
        box = t["hand_boxes_px256"] / INPUT_PX * grid
        centre, size = (box[..., :2] + box[..., 2:]) / 2, (box[..., 2:] - box[..., :2])
        valid = t.get("hand_valid", torch.ones(box.shape[:2], device=box.device))[..., None]
        # the target is the tight box; the network extends its own box 2.0x only to crop
        terms["hand_boxes"] = ((out["hand_centres_grid"] - centre).abs() * valid).mean() + \
            ((out["hand_sizes_grid"] - size).abs() * valid).mean()
        total = sum(self.weights[k] * v for k, v in terms.items())
        terms["total"] = total
        return terms
