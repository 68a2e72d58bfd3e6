"""The one reader of torch files (training checkpoints, segmenter checkpoints, the reference's
files): a truncated, corrupt or missing file is named with what to do, in the caller's error type."""
from __future__ import annotations

from pathlib import Path

import torch


def read_torch_file(path: str | Path, what: str = "checkpoint", error: type[Exception] = ValueError):
    """``torch.load`` of ``path`` on the CPU; anything unreadable raises ``error`` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} {path} not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises pickle, zip and runtime errors alike
        raise error(f"{what} {path} is unreadable ({str(e).splitlines()[0][:200] if str(e) else type(e).__name__}): "
                    "truncated or not a torch file; copy or write it again") from e


def describe_checkpoint(path: str | Path) -> dict:
    """How a training checkpoint was made: the run's TrainConfig, its step and epoch, the best
    validation error, and the body and catalog it belongs to."""
    ck = read_torch_file(path)
    state = ck.get("state", {}) if isinstance(ck, dict) else {}
    if not state:
        raise ValueError(f"{path} holds weights only (no training state): nothing to describe")
    return {"checkpoint": str(path), "config": state.get("config"), "body": state.get("body"),
            "step": state.get("step"), "epoch": state.get("epoch"),
            "best_val_mpvpe_mm": state.get("best_val_mpvpe_mm"),
            "refine_residual": state.get("refine_residual"),
            "body_sha256": state.get("body_sha256"), "catalog_sha256": state.get("catalog_sha256"),
            "train_config": state.get("train_config", "not recorded (trained before TrainConfig was saved)"),
            "provenance": state.get("provenance", {})}
