"""What CPU this is (torch-free): every timing is printed next to it."""
from __future__ import annotations

import os
import platform
from pathlib import Path

ISA_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_int8", "avx512_vnni", "avx_vnni")


def cpu_info() -> dict:
    """{"cpu": model name, "isa": the matrix-relevant flags present, "cores": logical CPUs}."""
    flags, model = "", platform.processor()
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        flags = next((ln for ln in lines if ln.startswith("flags")), "")
        model = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), model)
    except OSError:
        pass
    return {"cpu": model, "isa": [f for f in ISA_FLAGS if f" {f}" in flags + " "], "cores": os.cpu_count()}
