"""One way to open an onnxruntime session (options, provider, threads), with a clear error."""
from __future__ import annotations

from pathlib import Path


def open_session(path: Path, threads: int = 0, error=ValueError, providers=None):
    """A CPU session of ``path``: ``threads`` intra-op threads (0: onnxruntime's default), one
    inter-op thread, all graph optimisations. A file onnxruntime cannot load raises ``error``
    naming it."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(str(path), so, providers=providers or ["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise error(f"{path} could not be loaded as an ONNX model ({str(e).splitlines()[0][:200]}); "
                    "check the file or export it again") from e
