"""One way to open an onnxruntime session (options, provider, threads), with a clear error."""
from __future__ import annotations

from pathlib import Path


def open_session(path: Path, threads: int = 0, error=ValueError, providers=None, spin: bool = True):
    """A CPU session of ``path``: ``threads`` intra-op threads (0: onnxruntime's default), one
    inter-op thread, all graph optimisations. A file onnxruntime cannot load raises ``error``
    naming it.

    ``spin=False`` for the small models that run just before the network (person model,
    segmenters): their idle pool threads would otherwise spin on the cores the network's next call
    needs (measured on 2 cores: the network's call 84 -> 120 ms right after the person model with
    spinning, 82 ms without; docs/BENCHMARKS.md)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if not spin:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(path), so, providers=providers or ["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise error(f"{path} could not be loaded as an ONNX model ({str(e).splitlines()[0][:200]}); "
                    "check the file or export it again") from e
