"""OpenVINO's CPU plugin settings and output names, shared by the one-model engine (hoitg.core.runtime.runtime) and
the mixed-precision segments (hoitg.core.runtime.mixed). Torch-free; imports nothing of the project."""
from __future__ import annotations


def openvino_config(precision: str, threads: int = 0) -> dict:
    """The CPU plugin's settings for every OpenVINO engine (one model, or openvino-mixed's segments).
    No pinning: the service's other thread pools (the person model, decoding) share these cores, and
    pinned OpenVINO threads wait for them (f32, medians of 12 interleaved runs in one process: 1.02x
    onnxruntime pinned, 1.17-1.20x unpinned; docs/BENCHMARKS.md)."""
    cfg = {"INFERENCE_PRECISION_HINT": precision, "PERFORMANCE_HINT": "LATENCY", "ENABLE_CPU_PINNING": False}
    if threads:
        cfg["INFERENCE_NUM_THREADS"] = int(threads)
    return cfg


def openvino_output_names(compiled, wanted) -> list[str]:
    """A compiled model's outputs by the names in ``wanted`` (an output tensor can carry several
    names and OpenVINO may pick an internal one as its "any" name)."""
    return [next((n for n in sorted(o.get_names()) if n in wanted), o.get_any_name()) for o in compiled.outputs]
