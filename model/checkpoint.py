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
