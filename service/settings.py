"""Service settings: one pydantic-settings class, read from HOITG_* environment variables
(CLI flags of ``hoitg serve`` override them)."""
from __future__ import annotations

from pathlib import Path

from pydantic import field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


def default_export_dir() -> Path:
    # exports/default at the repository root (editable install), else next to the package
    here = Path(__file__).resolve().parent
    for cand in (here.parent / "exports" / "default", here.parent.parent / "exports" / "default"):
        if (cand / "manifest.json").is_file():
            return cand
    return here.parent / "exports" / "default"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="HOITG_")

    export_dir: Path = default_export_dir()
    host: str = "127.0.0.1"
    port: int = 8000
    threads: int = 0  # onnxruntime intra-op threads, 0 = all cores
    # the inference runtime (docs/SERVICE.md, "Runtime"): auto measures those available here on the
    # bundle's probe inputs and keeps the fastest within the tolerance of onnxruntime fp32
    runtime: str = "auto"
    runtime_tolerance_mm: float | None = None  # None: the bundle's, else 1 mm (mean vertex deviation)
    allow_deviation: bool = False
    max_batch: int = 4  # micro-batch size of one ORT call
    max_wait_ms: float = 5.0  # how long the batcher waits to fill a batch
    queue_size: int = 32  # requests waiting for inference; beyond it: 503
    max_upload_mb: float = 40.0  # the whole request body (image, masks, fields); beyond it: 413
    drain_mb: float = 64.0  # past the limit, how much more body is read (and dropped) so the 413 reaches the client
    max_megapixels: float = 50.0  # checked from the image's header, before decoding: 413 (48 MP phone photos pass)
    reduced_decode: bool = True  # a large photo worked at 1/k: its JPEG decoded at 1/k in the DCT domain (false: in
    # full, then averaged down; slower, the answers the same within 8-bit rounding; and a photo sent without masks
    # worked at its own size; docs/SERVICE.md, "Large photos")
    request_timeout_s: float = 60.0  # every stage of a request together; beyond it: 503
    header_timeout_s: float = 30.0  # a connection whose request headers are not complete by then is closed
    body_timeout_s: float = 30.0  # an upload with no data for this long: 408, the connection closed
    warmup: bool = True
    malloc_arenas: int = 2  # glibc malloc arenas (0: glibc's default, 8 per core); fewer hold less freed memory
    warmup_runs: int = 1  # inferences before /readyz says ready
    shutdown_grace_s: float = 30.0  # on SIGTERM: how long in-flight requests may take to finish
    # security (docs/SERVICE.md, "Security"): an API key on every endpoint but the health probes;
    # CORS only for the origins listed (comma-separated; "*" for any)
    api_key: str | None = None
    log_format: str = "text"  # text | json (one JSON object a line, with the request id)
    cors_origins: str = ""
    # masks when a request has none (docs/SERVICE.md, "Masks"): an external Detectron-style
    # ONNX instance segmenter (with its JSON description), then the bundle's segmenter.onnx
    segmenter: Path | None = None
    segmenter_config: Path | None = None
    bundled_segmenter: bool = True
    # the bundle's person model (MediaPipe BlazePose on ONNX): the person's mask and landmarks
    person_model: bool = True
    # refinement after the network (docs/SERVICE.md, "Refinement"): none|object|human|pose|all|thorough
    refine: str = "all"

    @field_validator("refine", "runtime")
    @classmethod
    def _one_of(cls, v: str, info) -> str:
        """A mode the server knows (a bad one stops ``hoitg serve`` at start-up, exit 2, naming them)."""
        from hoitg.core.fit.refine import MODES
        from hoitg.core.runtime.runtime import RUNTIMES

        allowed = {"refine": MODES, "runtime": RUNTIMES}[info.field_name]
        v = v.strip().lower()
        if v not in allowed:
            raise ValueError(f"{info.field_name} must be one of {'|'.join(allowed)}, not {v[:40]!r}")
        return v

    @field_validator("log_format")
    @classmethod
    def _log_format(cls, v: str) -> str:
        if v not in ("text", "json"):
            raise ValueError(f"log_format must be text or json, not {v[:40]!r}")
        return v
