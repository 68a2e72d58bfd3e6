"""Flags several commands share (the network a command builds; the segmenters for requests
without masks). Torch-free: ``hoitg --help`` and the serving install read them."""
from __future__ import annotations


def model_args(p):
    p.add_argument("--config", default="lite", help="network configuration: paper or lite (default lite)")
    p.add_argument("--body", default="anny", choices=["anny", "smplh"], help="body model (default anny)")
    p.add_argument("--smplh-dir", help="folder with SMPLH_NEUTRAL.pkl/.npz (smplh without it: structure-only)")


def seg_args(p):
    g = p.add_argument_group("masks for requests that send none (docs/SERVICE.md)")
    g.add_argument("--segmenter", help="an external ONNX instance segmenter with Detectron2-style outputs "
                   "(boxes, classes, scores, masks), tried before the bundle's own (HOITG_SEGMENTER)")
    g.add_argument("--segmenter-config", help="JSON describing its input and outputs (HOITG_SEGMENTER_CONFIG)")
    g.add_argument("--no-bundled-segmenter", action="store_true",
                   help="do not use the bundle's segmenter.onnx (the object's U-Net)")
    g.add_argument("--no-person-model", action="store_true",
                   help="do not use the bundle's person model (BlazePose): without it the U-Net, trained on "
                        "renders only, makes the person's mask and a photo without a person is not refused")
