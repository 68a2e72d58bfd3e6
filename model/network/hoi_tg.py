"""The HOI-TG network (CVPR 2025) in one file: init stage, queries, TG encoder, outputs.

Reads top to bottom like the paper (and ``shared/reference/ARCHITECTURE.md``):
InitStage (Hand4Whole-style: body backbone, PositionNet, BoxNet, HandRoI, hand and
body RotationNets, ObjectRegressor) -> body model -> queries (73 joints + 431
vertices + 64 object keypoints, features grid-sampled at their projections) ->
TGEncoder (three blocks of transformer layers with Human and Object Graph Residual
Blocks) -> refined joints, vertices 431 -> 1723 -> full, object keypoints -> R, T.

Units: "grid units" are coordinates on the stride-32 feature grid (8x8 at 256 px);
"px256" pixels of the 256x256 body input. The configurations live in ``CONFIGS``.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from hoitg.core.bundle.bundle import Preprocessing
from hoitg.model.body.joints import (
    HAND_MCP_INDICES, NUM_JOINTS,
)
from hoitg.model.network.geometry import procrustes, rot6d_to_matrix
from hoitg.model.network.resnet import ResNet

FOCAL_PX256 = 1000.0  # focal length of the virtual camera at the 256 body input
INPUT_PX = Preprocessing.body_input_px  # the paper's input sizes, written down once (hoitg.core.bundle.bundle)
CROP_PX = Preprocessing.crop_px
CAMERA_DEPTH_SCALE = math.sqrt(FOCAL_PX256 * FOCAL_PX256 * 2 * 2 / (INPUT_PX * INPUT_PX))  # 7.8125


@dataclass(frozen=True)
class HOITGConfig:
    """Every size of the network. ``paper`` reproduces the reference layout."""

    name: str = "paper"
    body_backbone: str = "resnet50"
    hand_backbone: str = "resnet50"
    body_backbone_width: int = 64
    hand_backbone_width: int = 64
    num_objects: int = 20
    depth_bins: int = 8
    body_position_joints: int = 25
    hand_position_joints: int = 20
    rotation_channels: int = 512  # the 1x1 convs of the rotation nets
    box_channels: int = 256  # BoxNet deconvs
    hand_roi_px: int = 256  # RoIAlign output
    hand_box_extension: float = 2.0
    encoder_dims: tuple = (1024, 512, 256)
    encoder_layers: int = 4
    encoder_heads: int = 4
    object_graph_blocks: tuple = (2,)  # which encoder blocks (1-based) hold the Object Graph block
    num_joints: int = NUM_JOINTS
    num_coarse_vertices: int = 431
    num_object_keypoints: int = 64
    # The reference's encoder outputs the refined coordinates themselves. ``True`` makes them
    # corrections: to the init coordinates the tokens carry, and, upsampled, to the init mesh at
    # 1723 and full resolution (the last linear starts at zero, so an untrained encoder returns
    # the init stage's meshes): what lets a CPU-trained network's refinement help from step 0.
    refine_residual: bool = False
    # The reference restores hand boxes from the BoxNet's signed sizes (a negative size gives a
    # box with x2 < x1, which RoIAlign reads as a 1-pixel RoI at x1, y1). ``paper`` keeps that so
    # the official weights reproduce exactly; ``lite`` takes the sizes' magnitudes.
    hand_box_signed_sizes: bool = True


CONFIGS = {
    "paper": HOITGConfig(),
    # Same architecture and token counts, scaled for training on a 2-core CPU; the encoder refines
    # by residual (refine_residual, docs/NETWORK.md).
    "lite": HOITGConfig(name="lite", body_backbone="resnet18", hand_backbone="resnet18", body_backbone_width=48,
                        hand_backbone_width=32, rotation_channels=128,
                        box_channels=64, hand_roi_px=128, encoder_dims=(256, 128, 64), refine_residual=True,
                        hand_box_signed_sizes=False),
}


def get_config(name: str, **overrides) -> HOITGConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown configuration {name!r}; choose one of {', '.join(CONFIGS)}")
    return replace(CONFIGS[name], **overrides)


# ------------------------------------------------------------------------ helpers
def soft_argmax_3d(heatmaps: torch.Tensor, depth: int):
    """heatmaps [B, J*D, H, W] -> coords [B, J, 3] (x, y, z in grid units), probs [B, J*D, H, W]."""
    b, jd, h, w = heatmaps.shape
    j = jd // depth
    prob = heatmaps.reshape(b, j, depth * h * w).softmax(-1).reshape(b, j, depth, h, w)
    ar = lambda n: torch.arange(n, dtype=prob.dtype, device=prob.device)  # noqa: E731
    x = (prob.sum((2, 3)) * ar(w)).sum(-1)
    y = (prob.sum((2, 4)) * ar(h)).sum(-1)
    z = (prob.sum((3, 4)) * ar(depth)).sum(-1)
    return torch.stack([x, y, z], -1), prob.reshape(b, jd, h, w)


def soft_argmax_2d(heatmaps: torch.Tensor) -> torch.Tensor:
    """[B, J, H, W] -> [B, J, 2] (x, y) in map pixels."""
    b, j, h, w = heatmaps.shape
    prob = heatmaps.reshape(b, j, h * w).softmax(-1).reshape(b, j, h, w)
    ar = lambda n: torch.arange(n, dtype=prob.dtype, device=prob.device)  # noqa: E731
    return torch.stack([(prob.sum(2) * ar(w)).sum(-1), (prob.sum(3) * ar(h)).sum(-1)], -1)


def sample_features(fmap: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear features at pixel coordinates of the map (align_corners=True).

    fmap [B, C, H, W], xy [B, N, 2] -> [B, N, C].
    """
    h, w = fmap.shape[-2:]
    grid = torch.stack([xy[..., 0] / (w - 1) * 2 - 1, xy[..., 1] / (h - 1) * 2 - 1], -1)
    out = F.grid_sample(fmap, grid[:, :, None, :], mode="bilinear", padding_mode="zeros", align_corners=True)
    return out[..., 0].transpose(1, 2)


def roi_align(image: torch.Tensor, boxes: torch.Tensor, out_px: int, max_ratio: int = 4) -> torch.Tensor:
    """RoIAlign (aligned=False, adaptive sampling ratio, as torchvision) with grid_sample.

    image [B, C, H, W], boxes [B, 4] xyxy in image pixels -> [B, C, out_px, out_px].
    The adaptive ratio ceil(roi / out) is data dependent; it is realised with a fixed
    ``max_ratio`` of candidate samples per bin and a mask, so the graph exports.
    """
    b, c, h, w = image.shape
    x1, y1, x2, y2 = boxes.unbind(-1)
    roi_w = torch.clamp(x2 - x1, min=1.0)
    roi_h = torch.clamp(y2 - y1, min=1.0)
    rw = torch.clamp(torch.ceil(roi_w / out_px), 1, max_ratio)  # [B]
    rh = torch.clamp(torch.ceil(roi_h / out_px), 1, max_ratio)
    k = torch.arange(max_ratio, dtype=image.dtype, device=image.device)
    p = torch.arange(out_px, dtype=image.dtype, device=image.device)
    # sample coordinates [B, out, R]
    xs = x1[:, None, None] + (roi_w / out_px)[:, None, None] * (p[None, :, None] + (k[None, None, :] + 0.5) / rw[:, None, None])
    ys = y1[:, None, None] + (roi_h / out_px)[:, None, None] * (p[None, :, None] + (k[None, None, :] + 0.5) / rh[:, None, None])
    mx = (k[None, :] < rw[:, None]).to(image.dtype)  # [B, R]
    my = (k[None, :] < rh[:, None]).to(image.dtype)
    valid_x = ((xs >= -1) & (xs <= w)).to(image.dtype)
    valid_y = ((ys >= -1) & (ys <= h)).to(image.dtype)
    xs_c = xs.clamp(0, w - 1)
    ys_c = ys.clamp(0, h - 1)
    # grid [B, out*R (rows), out*R (cols), 2]
    gx = (xs_c / (w - 1) * 2 - 1).reshape(b, 1, out_px * max_ratio).expand(b, out_px * max_ratio, out_px * max_ratio)
    gy = (ys_c / (h - 1) * 2 - 1).reshape(b, out_px * max_ratio, 1).expand(b, out_px * max_ratio, out_px * max_ratio)
    samples = F.grid_sample(image, torch.stack([gx, gy], -1), mode="bilinear", padding_mode="zeros", align_corners=True)
    wx = (valid_x * mx[:, None, :] / rw[:, None, None]).reshape(b, 1, 1, out_px * max_ratio)
    wy = (valid_y * my[:, None, :] / rh[:, None, None]).reshape(b, 1, out_px * max_ratio, 1)
    samples = samples * wx * wy
    return samples.reshape(b, c, out_px, max_ratio, out_px, max_ratio).sum((3, 5))


def conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def hand_box_from_centre_size(centre: torch.Tensor, size: torch.Tensor, grid: int, extension: float,
                              signed: bool = True) -> torch.Tensor:
    """Centre and size in grid units -> square box extended ``extension`` x, xyxy in px256.

    ``signed``: the reference's rule, which squares the box on the signed width and height
    (both become the larger signed value), so a negative size yields x2 < x1; otherwise the
    sizes' magnitudes are used.
    """
    scale = INPUT_PX / grid
    c = centre * scale
    s = (size if signed else size.abs()) * scale
    side = torch.maximum(s[..., 0], s[..., 1]) * extension
    half = side[..., None] / 2
    return torch.cat([c - half, c + half], -1)


# ------------------------------------------------------------------------ init stage
class PositionNet(nn.Module):
    """1x1 conv to J x D heatmaps, 3D soft-argmax."""

    def __init__(self, cin: int, joints: int, depth: int):
        super().__init__()
        self.depth = depth
        self.conv = nn.Sequential(nn.Conv2d(cin, joints * depth, 1))

    def forward(self, f):
        return soft_argmax_3d(self.conv(f), self.depth)  # [B,J,3] grid units, heatmaps


class BoxNet(nn.Module):
    """Hand boxes from F and the body joint heatmaps: centres by 2D soft-argmax, sizes by MLPs."""

    def __init__(self, cin: int, ch: int):
        super().__init__()
        layers, c = [], cin
        for _ in range(3):
            layers += [nn.ConvTranspose2d(c, ch, 4, 2, 1, bias=False), nn.BatchNorm2d(ch), nn.ReLU(inplace=True)]
            c = ch
        self.deconv = nn.Sequential(*layers)
        self.bbox_center_out = nn.Sequential(nn.Conv2d(ch, 2, 1))
        self.lhand_size = nn.Sequential(nn.Linear(ch, ch), nn.ReLU(inplace=True), nn.Linear(ch, 2))
        self.rhand_size = nn.Sequential(nn.Linear(ch, ch), nn.ReLU(inplace=True), nn.Linear(ch, 2))

    def forward(self, f, heatmaps):
        x = self.deconv(torch.cat([f, heatmaps], 1))  # [B,ch,8H,8W]
        centres = soft_argmax_2d(self.bbox_center_out(x))  # [B,2,2] in 64-map pixels
        feats = sample_features(x, centres.detach())  # [B,2,ch]
        lsize = self.lhand_size(feats[:, 0])
        rsize = self.rhand_size(feats[:, 1])
        scale = f.shape[-1] / x.shape[-1]  # 64-map pixels -> grid units
        return centres * scale, torch.stack([lsize, rsize], 1)  # [B,2,2] grid units each


class HandRotationNet(nn.Module):
    def __init__(self, cin: int, ch: int, joints: int):
        super().__init__()
        self.hand_conv = conv_bn_relu(cin, ch)
        self.hand_pose_out = nn.Sequential(nn.Linear(joints * (ch + 3), 15 * 6))

    def forward(self, hand_feat, hand_joints):
        feats = sample_features(self.hand_conv(hand_feat), hand_joints[..., :2].detach())
        x = torch.cat([feats, hand_joints.detach()], -1).flatten(1)
        return self.hand_pose_out(x).reshape(-1, 15, 6)


class BodyRotationNet(nn.Module):
    def __init__(self, cin_body: int, cin_hand: int, ch: int, joints: int, betas: int = 10):
        super().__init__()
        self.body_conv = conv_bn_relu(cin_body, ch)
        self.lhand_conv = conv_bn_relu(cin_hand, ch)
        self.rhand_conv = conv_bn_relu(cin_hand, ch)
        n = (joints + 2 * len(HAND_MCP_INDICES)) * (ch + 3)
        self.root_pose_out = nn.Sequential(nn.Linear(n, 6))
        self.body_pose_out = nn.Sequential(nn.Linear(n, 21 * 6))
        self.shape_out = nn.Sequential(nn.Linear(cin_body, betas))
        self.cam_out = nn.Sequential(nn.Linear(cin_body, 3))

    def forward(self, f, body_joints, lhand_feat, lhand_joints, rhand_feat, rhand_joints):
        pooled = f.mean((2, 3))
        betas, cam = self.shape_out(pooled), self.cam_out(pooled)
        mcp = list(HAND_MCP_INDICES)
        parts = [
            (self.body_conv(f), body_joints),
            (self.lhand_conv(lhand_feat), lhand_joints[:, mcp]),
            (self.rhand_conv(rhand_feat), rhand_joints[:, mcp]),
        ]
        x = torch.cat([torch.cat([sample_features(fm, j[..., :2].detach()), j.detach()], -1) for fm, j in parts], 1)
        x = x.flatten(1)
        return self.root_pose_out(x), self.body_pose_out(x).reshape(-1, 21, 6), betas, cam


class ObjectRegressor(nn.Module):
    def __init__(self, cin: int):
        super().__init__()
        self.obj_pose_out = nn.Linear(cin, 6)
        self.obj_trans_out = nn.Linear(cin, 3)

    def forward(self, f):
        pooled = f.mean((2, 3))
        return rot6d_to_matrix(self.obj_pose_out(pooled)), self.obj_trans_out(pooled)


class InitStage(nn.Module):
    """Hand4Whole-style init: body pose/shape/camera, hand boxes and poses, object pose."""

    def __init__(self, cfg: HOITGConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = ResNet(cfg.body_backbone, in_channels=5, num_objects=cfg.num_objects,
                               width=cfg.body_backbone_width)
        self.hand_roi_net = nn.Module()
        self.hand_roi_net.backbone = ResNet(cfg.hand_backbone, in_channels=3, width=cfg.hand_backbone_width)
        cb, ch = self.backbone.out_channels, self.hand_roi_net.backbone.out_channels
        self.body_position_net = PositionNet(cb, cfg.body_position_joints, cfg.depth_bins)
        self.box_net = BoxNet(cb + cfg.body_position_joints * cfg.depth_bins, cfg.box_channels)
        self.hand_position_net = PositionNet(ch, cfg.hand_position_joints, cfg.depth_bins)
        self.hand_rotation_net = HandRotationNet(ch, cfg.rotation_channels, cfg.hand_position_joints)
        self.body_rotation_net = BodyRotationNet(cb, ch, cfg.rotation_channels, cfg.body_position_joints)
        self.objregressor = ObjectRegressor(cb)

    def forward(self, image: torch.Tensor, object_id: torch.Tensor) -> dict:
        b = image.shape[0]
        body_img = F.interpolate(image, (INPUT_PX, INPUT_PX))  # nearest, as the reference
        f = self.backbone(body_img, object_id)  # [B,C,8,8]
        grid = f.shape[-1]
        body_joints, heatmaps = self.body_position_net(f)  # [B,25,3] grid units
        centres, sizes = self.box_net(f, heatmaps)
        lbox = hand_box_from_centre_size(centres[:, 0], sizes[:, 0], grid, self.cfg.hand_box_extension,
                                         self.cfg.hand_box_signed_sizes)
        rbox = hand_box_from_centre_size(centres[:, 1], sizes[:, 1], grid, self.cfg.hand_box_extension,
                                         self.cfg.hand_box_signed_sizes)
        scale = CROP_PX / INPUT_PX
        rgb = image[:, :3]
        lcrop = roi_align(rgb, lbox.detach() * scale, self.cfg.hand_roi_px).flip(3)
        rcrop = roi_align(rgb, rbox.detach() * scale, self.cfg.hand_roi_px)
        hand_feat = self.hand_roi_net.backbone(torch.cat([lcrop, rcrop], 0))  # [2B,C,h,h]
        hand_joints, _ = self.hand_position_net(hand_feat)  # [2B,20,3] hand-crop grid units
        hand_pose = self.hand_rotation_net(hand_feat, hand_joints)  # [2B,15,6]
        hgrid = hand_feat.shape[-1]
        lhand_joints, rhand_joints = hand_joints[:b], hand_joints[b:]
        # the left hand was seen mirrored: unflip its joints' x and its features
        lx = ((self.cfg.hand_roi_px - 1 - lhand_joints[..., 0] / hgrid * self.cfg.hand_roi_px)
              / self.cfg.hand_roi_px * hgrid)
        lhand_joints = torch.cat([lx[..., None], lhand_joints[..., 1:]], -1)
        lhand_feat, rhand_feat = hand_feat[:b].flip(3), hand_feat[b:]
        root, body_pose, betas, cam = self.body_rotation_net(f, body_joints, lhand_feat, lhand_joints,
                                                             rhand_feat, rhand_joints)
        pose6d = torch.cat([root[:, None], body_pose, hand_pose[:b], hand_pose[b:]], 1)  # [B,52,6]
        cam_t = torch.cat([cam[:, :2], CAMERA_DEPTH_SCALE * torch.sigmoid(cam[:, 2:])], -1)
        obj_rot, obj_t = self.objregressor(f)
        return dict(features=f, body_joints_grid=body_joints, hand_joints_grid=torch.stack([lhand_joints, rhand_joints], 1),
                    hand_centres_grid=centres, hand_sizes_grid=sizes, hand_grid_size=hgrid, hand_boxes_px256=torch.stack([lbox, rbox], 1),
                    pose6d=pose6d, betas=betas, camera_translation=cam_t,
                    object_rotation_init=obj_rot, object_translation_init=obj_t)


# ------------------------------------------------------------------------ TG encoder
class TransformerLayer(nn.Module):
    """Post-norm self-attention layer: x = LN(x + MHA(x)); x = LN(x + W2 GELU(W1 x))."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        # self-attention; named cross_attn because the reference checkpoint's keys are (the importer
        # maps them one to one)
        self.cross_attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.linear1 = nn.Linear(d, d)
        self.linear2 = nn.Linear(d, d)
        self.norm = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.scale = 1.0 / math.sqrt(d // heads)

    def attention(self, x):
        # nn.MultiheadAttention's parameters, computed explicitly: its fused eval fast
        # path has no ONNX export.
        b, n, d = x.shape
        h = self.cross_attn.num_heads
        qkv = F.linear(x, self.cross_attn.in_proj_weight, self.cross_attn.in_proj_bias)
        q, k, v = qkv.reshape(b, n, 3, h, d // h).permute(2, 0, 3, 1, 4).unbind(0)  # [B,h,N,d/h] each
        att = torch.softmax(q @ k.transpose(-1, -2) * self.scale, -1)
        y = (att @ v).transpose(1, 2).reshape(b, n, d)
        return self.cross_attn.out_proj(y)

    def forward(self, x):
        x = self.norm(x + self.attention(x))
        return self.norm2(x + self.linear2(F.gelu(self.linear1(x))))


class GraphLinear(nn.Module):
    """W x + b with W [out, in] (METRO's GraphLinear)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.W = nn.Parameter(torch.empty(cout, cin))
        self.b = nn.Parameter(torch.empty(cout))
        bound = 1 / math.sqrt(cin)
        nn.init.uniform_(self.W, -bound, bound)
        nn.init.uniform_(self.b, -bound, bound)

    def forward(self, x):
        return x @ self.W.t() + self.b


class GraphConvolution(nn.Module):
    """A @ (x @ weight) + bias, weight [in, out]."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(cin, cout))
        self.bias = nn.Parameter(torch.empty(cout))
        bound = 1 / math.sqrt(cout)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x, adjacency):
        return adjacency @ (x @ self.weight) + self.bias


class GraphResBlock(nn.Module):
    """The Human (and Object) Graph Residual Block: x + lin2(ReLU(LN(A lin1(ReLU(LN(x))))))."""

    def __init__(self, d: int):
        super().__init__()
        self.pre_norm = nn.LayerNorm(d, eps=1e-12)
        self.lin1 = GraphLinear(d, d // 2)
        self.norm1 = nn.LayerNorm(d // 2, eps=1e-12)
        self.conv = GraphConvolution(d // 2, d // 2)
        self.norm2 = nn.LayerNorm(d // 2, eps=1e-12)
        self.lin2 = GraphLinear(d // 2, d)

    def forward(self, x, adjacency):
        y = self.lin1(F.relu(self.pre_norm(x)))
        y = self.conv(F.relu(self.norm1(y)), adjacency)
        return x + self.lin2(F.relu(self.norm2(y)))


class TGEncoder(nn.Module):
    """Linear -> [4 x (layer, HGRB on vertex tokens, OGRB on object tokens)] x 3 widths -> Linear(3)."""

    def __init__(self, cfg: HOITGConfig, token_dim: int):
        super().__init__()
        self.cfg = cfg
        dims = cfg.encoder_dims
        self.trans_linear1 = nn.Linear(token_dim, dims[0])
        for i, d in enumerate(dims, start=1):
            if i > 1:
                setattr(self, f"trans_linear{i}", nn.Linear(dims[i - 2], d))
            setattr(self, f"Transformer_layer{i}", nn.ModuleList(TransformerLayer(d, cfg.encoder_heads)
                                                                 for _ in range(cfg.encoder_layers)))
            setattr(self, f"graphResBlock{i}", nn.ModuleList(GraphResBlock(d) for _ in range(cfg.encoder_layers)))
            if i in cfg.object_graph_blocks:
                setattr(self, f"ographResBlock{i}", nn.ModuleList(GraphResBlock(d) for _ in range(cfg.encoder_layers)))
        setattr(self, f"trans_linear{len(dims) + 1}", nn.Linear(dims[-1], 3))
        if cfg.refine_residual:
            self.zero_output()

    def zero_output(self):
        """Zero the last linear: a residual encoder then returns its input coordinates unchanged."""
        head = getattr(self, f"trans_linear{len(self.cfg.encoder_dims) + 1}")
        nn.init.zeros_(head.weight)
        nn.init.zeros_(head.bias)

    def forward(self, tokens, human_adjacency, object_adjacency):
        j, v = self.cfg.num_joints, self.cfg.num_coarse_vertices
        x = tokens
        for i in range(1, len(self.cfg.encoder_dims) + 1):
            x = getattr(self, f"trans_linear{i}")(x)
            layers, hblocks = getattr(self, f"Transformer_layer{i}"), getattr(self, f"graphResBlock{i}")
            oblocks = getattr(self, f"ographResBlock{i}", None)
            for k in range(self.cfg.encoder_layers):
                x = layers[k](x)
                parts = [x[:, :j], hblocks[k](x[:, j:j + v], human_adjacency), x[:, j + v:]]
                if oblocks is not None:
                    parts[2] = oblocks[k](parts[2], object_adjacency)
                x = torch.cat(parts, 1)
        return getattr(self, f"trans_linear{len(self.cfg.encoder_dims) + 1}")(x)


# ------------------------------------------------------------------------ the whole network
class SparseRowsApply(nn.Module):
    """A fixed row-sparse matrix applied by gather: out[:, i] = sum_k w[i,k] x[:, idx[i,k]]."""

    def __init__(self, rows):
        super().__init__()
        self.register_buffer("indices", torch.as_tensor(rows.indices, dtype=torch.int64))
        self.register_buffer("weights", torch.as_tensor(rows.weights, dtype=torch.float32))

    def forward(self, x):  # [B, M, C] -> [B, N, C]
        n, k = self.indices.shape
        g = x[:, self.indices.reshape(-1)].reshape(x.shape[0], n, k, x.shape[-1])
        return (g * self.weights[None, :, :, None]).sum(2)


def project_to_crop(points: torch.Tensor, cam_t: torch.Tensor) -> torch.Tensor:
    """Pelvis-relative points [B,N,3] + camera translation [B,3] -> normalised crop coords [B,N,2]
    (x = px256 / 256 - 0.5, the reference's projection)."""
    p = points + cam_t[:, None]
    return p[..., :2] / (p[..., 2:] + 1e-4) * (FOCAL_PX256 / INPUT_PX)


class HOITG(nn.Module):
    """image [B,5,512,512], object_id [B], object_keypoints [B,64,3], object_adjacency [B,64,64] -> dict."""

    def __init__(self, cfg: HOITGConfig, body, hierarchy):
        super().__init__()
        self.cfg = cfg
        self.body = body
        self.init_stage = InitStage(cfg)
        c = self.init_stage.backbone.out_channels
        self.tgformer = TGEncoder(cfg, c + 3)
        self.down_1723 = SparseRowsApply(hierarchy.down[0])
        self.down_431 = SparseRowsApply(hierarchy.down[1])
        self.up_1723 = SparseRowsApply(hierarchy.up[1])
        self.up_full = SparseRowsApply(hierarchy.up[0])
        self.register_buffer("human_adjacency", torch.as_tensor(hierarchy.adjacency_431, dtype=torch.float32))
        if hierarchy.sizes != [body.num_vertices, 1723, cfg.num_coarse_vertices]:
            raise ValueError(f"mesh hierarchy {hierarchy.sizes} does not fit the body ({body.num_vertices} vertices)")

    def forward(self, image, object_id, object_keypoints, object_adjacency) -> dict:
        init = self.init_stage(image, object_id)
        body = self.body(init["betas"], init["pose6d"])
        verts_full = body["vertices"]  # [B,V,3] pelvis-relative
        verts_431 = self.down_431(self.down_1723(verts_full))
        obj_kps_init = object_keypoints @ init["object_rotation_init"].transpose(1, 2) + init["object_translation_init"][:, None]
        points = torch.cat([body["joints"], verts_431, obj_kps_init], 1).detach()  # [B,568,3]
        grid = init["features"].shape[-1]
        xy = (project_to_crop(points, init["camera_translation"].detach()) + 0.5) * grid
        feats = sample_features(init["features"], xy)  # [B,568,C]
        out = self.tgformer(torch.cat([feats, points], -1), self.human_adjacency, object_adjacency)
        j, v = self.cfg.num_joints, self.cfg.num_coarse_vertices
        if self.cfg.refine_residual:
            # corrections to the init coordinates at every mesh level: the full mesh keeps the
            # init mesh's detail that the 431 -> 1723 -> full upsampling alone would smooth away
            init_1723 = self.down_1723(verts_full).detach()
            d431 = out[:, j:j + v]
            d1723 = self.up_1723(d431)
            joints, kps = points[:, :j] + out[:, :j], points[:, j + v:] + out[:, j + v:]
            v431, v1723, vfull = points[:, j:j + v] + d431, init_1723 + d1723, verts_full.detach() + self.up_full(d1723)
        else:
            joints, v431, kps = out[:, :j], out[:, j:j + v], out[:, j + v:]
            v1723 = self.up_1723(v431)
            vfull = self.up_full(v1723)
        s, rot, t = procrustes(object_keypoints, kps, scale=True)
        init.pop("features")
        return dict(
            human_vertices=vfull, human_vertices_1723=v1723, human_vertices_431=v431, human_joints=joints,
            object_keypoints_refined=kps, object_rotation=rot, object_translation=t,
            init_vertices=verts_full, init_joints=body["joints"], object_keypoints_init=obj_kps_init, **init,
        )


# ------------------------------------------------------------------------ building and describing
def build_network(config: str | HOITGConfig = "lite", body="anny", smplh_dir=None, **overrides) -> HOITG:
    """``body``: a name ('anny', 'smplh' with ``smplh_dir``) or a loaded body model."""
    from hoitg.model.body import load_body_model
    from hoitg.model.network.mesh_hierarchy import hierarchy_for

    cfg = config if isinstance(config, HOITGConfig) else get_config(config, **overrides)
    body_model = load_body_model(body, smplh_dir) if isinstance(body, str) else body
    return HOITG(cfg, body_model, hierarchy_for(body_model))


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def per_module_params(net: HOITG) -> dict:
    out = {"total": count_params(net)}
    for name, m in net.init_stage.named_children():
        out[f"init_stage.{name}"] = count_params(m)
    for name, m in net.tgformer.named_children():
        out[f"tgformer.{name}"] = count_params(m)
    return out


def example_inputs(net: HOITG, batch: int = 1, seed: int = 0, catalog=None):
    from hoitg.core.bundle.catalog import load_catalog

    g = torch.Generator().manual_seed(seed)
    cat = catalog or load_catalog()
    ids = torch.arange(batch) % len(cat)
    image = torch.rand(batch, 5, CROP_PX, CROP_PX, generator=g)
    image[:, 3:] = (image[:, 3:] > 0.5).float()
    kps = torch.as_tensor(cat.keypoints_array()[ids.numpy()])
    adj = torch.as_tensor(cat.graphs_array()[ids.numpy()])
    return image, ids, kps, adj


def count_gmacs(net: HOITG, batch: int = 1) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    net.eval()
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        net(*example_inputs(net, batch))
    return fc.get_total_flops() / 2 / 1e9 / batch


def describe(config: str, body: str, smplh_dir=None) -> dict:
    net = build_network(config, body, smplh_dir)
    return {
        "config": config, "body": net.body.name, "body_vertices": net.body.num_vertices,
        "params": per_module_params(net),
        "tokens": {"joints": net.cfg.num_joints, "human": net.cfg.num_coarse_vertices, "object": net.cfg.num_object_keypoints},
        "gmacs": round(count_gmacs(net), 2),
        "configuration": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(net.cfg).items()},
    }
