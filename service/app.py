"""The FastAPI app: thin routes over a Runtime created once at start-up.

Endpoints: POST /v1/reconstruct, GET /v1/objects, /healthz (alive), /readyz (bundle
loaded and warmed up), /metrics (Prometheus), /docs (OpenAPI), / (web page).
Errors are JSON ``{"detail": "..."}`` with a message a person can act on.
"""
from __future__ import annotations

import asyncio
import contextvars
import functools
import json
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
from fastapi import Depends, FastAPI, File, Form, Query, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

from hoitg import __version__
from hoitg.core.bundle import Bundle
from hoitg.core.catalog import UnknownObjectError
from hoitg.service.preprocess import InputError, prepare_inputs
from hoitg.service.guard import Guard, RequestIdFilter, request_id
from hoitg.service.refine import MODES, landmarks_for_fit, refine_result
from hoitg.service.segment import SegmenterError, build_chain
from hoitg.service.results import b64, build_result, mask_png, model_info
from hoitg.service.runtime import MicroBatcher, QueueFull, Runtime
from hoitg.service import schemas as S
from hoitg.service.schemas import Answer
from hoitg.service.settings import Settings

log = logging.getLogger("hoitg.service")
STATIC = Path(__file__).resolve().parent / "static"
ENDPOINTS = ("/v1/reconstruct", "/v1/objects", "/healthz", "/readyz", "/metrics", "/", "/v2/health/live",
             "/v2/health/ready", "/v2/models", "/v1/body/faces")
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1, 1.5, 2, 3, 5, 10, 30)


def mount_docs(app: FastAPI) -> None:
    """Swagger UI at /docs from the swagger-ui-bundle package's own files (Apache-2.0), not a CDN:
    the page works offline."""
    from fastapi.openapi.docs import get_swagger_ui_html
    from fastapi.staticfiles import StaticFiles
    from swagger_ui_bundle import swagger_ui_path

    app.mount("/docs-assets", StaticFiles(directory=swagger_ui_path), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def docs():
        return get_swagger_ui_html(openapi_url=app.openapi_url, title="HOI-TG API",
                                   swagger_js_url="/docs-assets/swagger-ui-bundle.js",
                                   swagger_css_url="/docs-assets/swagger-ui.css",
                                   swagger_favicon_url="/docs-assets/favicon-32x32.png")


def _libc():
    """glibc, for mallopt/malloc_trim; None elsewhere (musl, macOS): nothing is tuned there."""
    import ctypes
    import ctypes.util

    try:
        lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        lib.malloc_trim  # noqa: B018 (glibc only)
        return lib
    except (OSError, AttributeError):
        return None


_LIBC = _libc()
M_ARENA_MAX = -8


def limit_malloc_arenas(n: int = 2) -> None:
    """Fewer glibc arenas: each request thread would otherwise keep an arena of its own full of
    freed photo buffers (the server's resident memory grew by ~500 MB under load and stayed)."""
    if _LIBC is not None:
        _LIBC.mallopt(M_ARENA_MAX, n)


class Metrics:
    def __init__(self):
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("hoitg_requests", "HTTP requests", ["endpoint", "code"], registry=r)
        self.latency = Histogram("hoitg_request_latency_seconds", "request latency", ["endpoint"],
                                 buckets=LATENCY_BUCKETS, registry=r)
        self.stage = Histogram("hoitg_stage_latency_seconds", "latency of each stage of /v1/reconstruct", ["stage"],
                               buckets=LATENCY_BUCKETS, registry=r)
        self.batch = Histogram("hoitg_inference_batch_size", "images per ORT call", buckets=(1, 2, 3, 4, 6, 8, 12, 16, 32),
                               registry=r)
        self.queue = Gauge("hoitg_queue_depth", "requests waiting for inference", registry=r)
        self.errors = Counter("hoitg_errors", "error answers", ["code"], registry=r)
        # the process (memory, CPU, open files) and the interpreter (version, garbage collection)
        from prometheus_client import GCCollector, PlatformCollector, ProcessCollector

        ProcessCollector(registry=r)
        PlatformCollector(registry=r)
        GCCollector(registry=r)


class State:
    def __init__(self, settings: Settings):
        self.settings = settings
        self.metrics = Metrics()
        self.bundle: Bundle | None = None
        self.runtime: Runtime | None = None
        self.batcher: MicroBatcher | None = None
        self.segmenter = None  # a hoitg.service.segment.MaskChain
        self.ready = False
        self.error: str | None = None
        self.phase = "starting"
        self.admitted = 0  # /v1/reconstruct requests between admission and their answer
        self.before_inference = 0  # of those, the ones not yet through the network
        # request work (decoding, masks, refinement, GLB) runs here, apart from the inference thread,
        # so a deadline can give up on it (the thread finishes its bounded step; the answer is a 503)
        self._trimmed = 0.0
        self.pool = ThreadPoolExecutor(max(2, settings.max_batch + 2), thread_name_prefix="hoitg-request")

    def trim_memory(self, every_s: float = 1.0):
        """When the last request in progress ends (at most once a second), hand freed heap back
        to the system (glibc's malloc_trim): decoded photos and masks are large and short-lived."""
        now = time.monotonic()
        if now - self._trimmed < every_s or _LIBC is None:
            return
        self._trimmed = now
        # on a worker thread: trimming a large heap takes milliseconds the event loop should not wait
        self.pool.submit(_LIBC.malloc_trim, 0)

    async def off_loop(self, timeout: float, fn, *args):
        ctx = contextvars.copy_context()  # the request id follows into the thread's log lines
        fut = asyncio.get_running_loop().run_in_executor(self.pool, functools.partial(ctx.run, fn, *args))
        return await asyncio.wait_for(fut, timeout)


class ErrorBody(BaseModel):
    """Every error answer: what was wrong and what to do."""
    detail: str


def _errors(*codes: int) -> dict:
    why = {400: "the upload could not be read (empty, corrupt or truncated)",
           401: "an API key is needed (HOITG_API_KEY is set)", 404: "unknown object name or id",
           406: "the Accept header allows neither application/json nor model/gltf-binary",
           413: "the upload or the image is too large", 415: "the image is not a JPEG or PNG",
           422: "a field is malformed or out of bounds (the message names it)",
           500: "an unexpected error; the message has the request id to report",
           503: "not ready yet, busy, or the request ran out of time (see Retry-After)"}
    return {c: {"model": ErrorBody, "description": why[c]} for c in codes}


class ObjectInfo(BaseModel):
    name: str
    id: int
    keypoints: list[list[float]]
    extents_m: list[float]
    vertex_count: int


def create_app(settings: Settings | None = None, bundle: Bundle | None = None, segmenter=None,
               runtime=None) -> FastAPI:
    """The app; ``bundle`` (already loaded and verified) and ``segmenter`` (its MaskChain, already
    built from the settings) save loading them again at start-up."""
    settings = settings or Settings()
    state = State(settings)

    async def start_up():
        """Load, build and warm up in the background: the port is open from the start and
        /readyz answers 503 until this ends (or says why it failed)."""
        loop = asyncio.get_running_loop()
        try:
            state.phase = "loading the bundle"
            state.bundle = bundle or await loop.run_in_executor(None, Bundle.load, settings.export_dir)
            state.phase = "choosing the runtime" if settings.runtime == "auto" else "opening the inference session"
            state.runtime = runtime or await loop.run_in_executor(
                None, functools.partial(Runtime, state.bundle, settings.threads, runtime=settings.runtime,
                                        tolerance_mm=settings.runtime_tolerance_mm,
                                        allow_deviation=settings.allow_deviation))
            state.phase = "opening the segmenters"
            state.segmenter = segmenter if segmenter is not None else await loop.run_in_executor(
                None, build_chain, state.bundle, settings.segmenter, settings.segmenter_config,
                settings.bundled_segmenter, settings.threads, settings.person_model)
            state.batcher = MicroBatcher(state.runtime, settings.max_batch, settings.max_wait_ms, settings.queue_size,
                                         lambda n, dt: state.metrics.batch.observe(n), lambda: state.before_inference)
            state.batcher.start()
            if settings.warmup:
                state.phase = "warming up"
                for _ in range(max(1, settings.warmup_runs)):
                    dt = await loop.run_in_executor(None, state.runtime.warmup)
                log.info("warm-up inference: %.0f ms", dt * 1000)
            state.ready = True
            state.phase = "ready"
            log.info("serving %s (%s, %d objects) from %s", state.bundle.name, state.bundle.manifest["config"],
                     len(state.bundle.catalog), state.bundle.root)
        except Exception as e:  # the process stays up and /readyz says why
            state.error = f"{type(e).__name__}: {e}"
            state.phase = "failed"
            log.exception("start-up failed")

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        task = asyncio.get_running_loop().create_task(start_up())
        yield
        state.ready = False
        task.cancel()
        if state.batcher is not None:
            await state.batcher.stop()
        state.pool.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(title="HOI-TG", version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="3D human-object interaction from one image: human mesh, object R and T, GLB.")
    mount_docs(app)
    app.state.hoitg = state

    def get_state() -> State:
        return state

    def on_answer(path, code, seconds):
        endpoint = path if path in ENDPOINTS else "other"
        state.metrics.requests.labels(endpoint, str(code)).inc()
        state.metrics.latency.labels(endpoint).observe(seconds)
        if code >= 400:
            state.metrics.errors.labels(str(code)).inc()

    if settings.cors_origins.strip():
        from starlette.middleware.cors import CORSMiddleware

        origins = [o.strip() for o in settings.cors_origins.split(",") if o.strip()]
        app.add_middleware(CORSMiddleware, allow_origins=origins, allow_methods=["GET", "POST"],
                           allow_headers=["*"], expose_headers=["X-Request-ID", "X-HOITG-Rotation",
                                                                "X-HOITG-Translation"])
    app.add_middleware(Guard, max_body_bytes=int(settings.max_upload_mb * 2**20) + 64 * 1024,
                       drain_bytes=int(settings.drain_mb * 2**20), api_key=settings.api_key, on_answer=on_answer)

    @app.exception_handler(Exception)
    async def unexpected(request, exc: Exception):
        rid = request.scope.get("hoitg.request_id") or request_id.get()
        log.error("unexpected error in %s %s (request %s)", request.method, request.url.path, rid,
                  exc_info=(type(exc), exc, exc.__traceback__))
        return _error(500, f"internal error (request id {rid}): the server logged it; please report it with "
                           "this id", {"X-Request-ID": rid, "X-Content-Type-Options": "nosniff"})

    @app.exception_handler(InputError)
    async def input_error(request, exc: InputError):
        return _error(exc.status, exc.message)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request, exc: RequestValidationError):
        parts = []
        for e in exc.errors():
            loc = ".".join(str(x) for x in e.get("loc", []) if x not in ("body", "query"))
            parts.append(f"{loc}: {e.get('msg')}")
        return _error(422, "; ".join(parts) or "invalid request")

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request, exc: StarletteHTTPException):
        return _error(exc.status_code, str(exc.detail), exc.headers)

    @app.get("/healthz", summary="liveness: the process answers", response_model=S.Health, responses=_errors(500))
    async def healthz():
        return {"status": "alive"}

    @app.get("/readyz", summary="readiness: bundle loaded and warm-up inference done", response_model=S.Ready,
             responses=_errors(500, 503))
    async def readyz(s: State = Depends(get_state)):
        if not s.ready:
            if s.error:
                return _error(503, f"not ready: start-up failed ({s.error}); see the server's log", {"Retry-After": "30"})
            return _not_ready(s)
        pm = s.bundle.manifest.get("person_model") if (s.segmenter and s.segmenter.person_model) else None
        return {"status": "ready", "model": model_info(s.bundle), "queue_depth": s.batcher.depth,
                "runtime": s.runtime.report,
                "segmenters": s.segmenter.names if s.segmenter else [],
                "person_model": None if pm is None else {
                    "kind": pm["kind"], "mediapipe_version": pm["mediapipe_version"], "licence": pm["licence"],
                    "files": pm["files"]}}

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response,
             responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}},
                              "description": "Prometheus text exposition format"}, **_errors(401, 500)})
    async def metrics(s: State = Depends(get_state)):
        s.metrics.queue.set(s.batcher.depth if s.batcher else 0)
        return Response(generate_latest(s.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/objects", response_model=list[ObjectInfo], summary="the object catalog",
             responses=_errors(401, 500, 503))
    async def objects(s: State = Depends(get_state)):
        if s.bundle is None:
            return _not_ready(s)
        return [ObjectInfo(name=o.name, id=i, keypoints=np.round(o.keypoints, 6).tolist(),
                           extents_m=[round(e, 4) for e in o.extents], vertex_count=len(o.vertices))
                for i, o in enumerate(s.bundle.catalog.objects)]

    @app.get("/v1/objects/{name}/mesh", summary="one object's template mesh (metres, its own frame)",
             response_model=S.Mesh, responses=_errors(401, 404, 422, 500, 503))
    async def object_mesh(name: str, s: State = Depends(get_state)):
        if s.bundle is None:
            return _not_ready(s)
        try:
            o = s.bundle.catalog[name]
        except UnknownObjectError as e:
            return _error(404, str(e))
        return {"name": o.name, "vertices": np.round(o.vertices, 6).tolist(), "faces": np.asarray(o.faces).tolist()}

    @app.get("/v1/body/faces", summary="the human mesh's triangles (the same for every answer)",
             response_model=S.BodyFaces, responses=_errors(401, 500, 503))
    async def body_faces(s: State = Depends(get_state)):
        if s.bundle is None:
            return _not_ready(s)
        return {"body": s.bundle.manifest["body"]["model"], "vertex_count": int(s.bundle.manifest["body"]["vertex_count"]),
                "faces": np.asarray(s.bundle.faces).tolist()}

    # ---------------------------------------------------------------- Open Inference Protocol (v2)
    # health and metadata as KServe / Triton clients expect them; inference stays /v1/reconstruct
    @app.get("/v2/health/live", summary="OIP liveness", response_model=S.Live, responses=_errors(500))
    async def v2_live():
        return {"live": True}

    @app.get("/v2/health/ready", summary="OIP readiness", response_model=S.ReadyFlag, responses=_errors(500, 503))
    async def v2_ready(s: State = Depends(get_state)):
        if not s.ready:
            return JSONResponse({"ready": False, "detail": f"not ready: {s.error or s.phase}"}, 503,
                                {"Retry-After": "1"})
        return {"ready": True}

    @app.get("/v2", summary="OIP server metadata", response_model=S.ServerMeta, responses=_errors(401, 500))
    async def v2_server():
        return {"name": "hoitg", "version": __version__, "extensions": []}

    @app.get("/v2/models", summary="the models this server serves", response_model=S.ModelList,
             responses=_errors(401, 500, 503))
    async def v2_models(s: State = Depends(get_state)):
        if s.bundle is None:
            return _not_ready(s)
        m = oip_metadata(s.bundle)
        return {"models": [{"name": m["name"], "versions": m["versions"], "platform": m["platform"],
                            "ready": s.ready}]}

    @app.get("/v2/models/{name}", summary="OIP model metadata: inputs and outputs of the network",
             response_model=S.OipModel, responses=_errors(401, 404, 422, 500, 503))
    async def v2_model(name: str, s: State = Depends(get_state)):
        if s.bundle is None:
            return _not_ready(s)
        if name != s.bundle.name:
            return _error(404, f"unknown model {name!r}: this server serves {s.bundle.name!r}")
        return oip_model(s)

    @app.get("/v2/models/{name}/ready", summary="OIP model readiness", response_model=S.ModelReady,
             responses=_errors(401, 404, 422, 500, 503))
    async def v2_model_ready(name: str, s: State = Depends(get_state)):
        if s.bundle is not None and name != s.bundle.name:
            return _error(404, f"unknown model {name!r}: this server serves {s.bundle.name!r}")
        if not s.ready:
            return JSONResponse({"name": name, "ready": False, "detail": f"not ready: {s.error or s.phase}"}, 503,
                                {"Retry-After": "1"})
        return {"name": name, "ready": True}

    @app.get("/", include_in_schema=False)
    async def index():
        return FileResponse(STATIC / "index.html")

    @app.post("/v1/reconstruct", summary="reconstruct the human and the object from one image",
              responses={200: {"model": Answer,
                               "content": {"model/gltf-binary": {"schema": {"type": "string", "format": "binary"}}},
                               "description": "the answer as JSON, or the GLB (format=glb or Accept)"},
                         **_errors(400, 401, 404, 406, 413, 415, 422, 500, 503)})
    async def reconstruct(
        request: Request,
        image: Annotated[UploadFile, File(description="JPEG or PNG photo")],
        object: Annotated[str, Form(min_length=1, description="catalog name (e.g. chairblack) or id")],
        human_mask: Annotated[Optional[UploadFile], File(description="mask of the person, image-sized")] = None,
        object_mask: Annotated[Optional[UploadFile], File(description="mask of the object, image-sized")] = None,
        instances: Annotated[Optional[str], Form(description="Detectron2/COCO-style instances JSON")] = None,
        bbox: Annotated[Optional[str], Form(description="[x, y, w, h] of the interaction region")] = None,
        object_box: Annotated[Optional[str], Form(description="[x, y, w, h] around the object: its mask is cut "
                                                              "out of the box by GrabCut when no object mask is sent")] = None,
        keypoints: Annotated[Optional[str], Form(description="the person's 2D landmarks, JSON [[x, y, score], ...]: "
                                                             "17 (COCO) or 33 (BlazePose) rows, photo px")] = None,
        refine_form: Annotated[Optional[str], Form(alias="refine", description="none|object|human|pose|all")] = None,
        focal_px: Annotated[Optional[str], Form(description="the photo camera's focal length, px: f or [fx, fy] "
                                                            "(the answer is then in that camera)")] = None,
        intrinsics: Annotated[Optional[str], Form(description="[fx, fy, cx, cy] of the photo's camera, px")] = None,
        focal_35mm: Annotated[Optional[str], Form(description="35 mm-equivalent focal length, mm (as phones "
                                                              "report it)")] = None,
        refine: Annotated[Optional[str], Query(description="fit the answer to the masks after the network: "
                                                           "none|object|human|pose|all (default: the server's)")] = None,
        format: Annotated[Optional[str], Query(pattern="^(json|glb)$")] = None,
        include: Annotated[Optional[str], Query(description="comma-separated: 'glb' embeds the GLB (base64) in "
                                                            "the JSON; 'vertices' adds both meshes' vertices "
                                                            "(faces: /v1/objects/{name}/mesh, /v1/body/faces)")] = None,
        return_masks: Annotated[bool, Query(description="return the masks used, as base64 PNG")] = False,
        s: State = Depends(get_state),
    ):
        if not s.ready:
            return _error(503, f"not ready yet: {s.phase}", {"Retry-After": "1"})
        answer_type = (GLB if format == "glb" else JSON) if format is not None else negotiate(
            request.headers.get("accept"))
        if answer_type is None:
            return _error(406, f"cannot answer as {request.headers.get('accept')!r}: this endpoint gives "
                               f"{JSON} or {GLB} (or send format=json|glb)")
        includes = {x.strip() for x in (include or "").split(",") if x.strip()}
        bad = includes - {"glb", "vertices"}
        if bad:
            return _error(422, f"include takes glb and/or vertices (comma-separated), not {sorted(bad)}")
        st = s.settings
        # admission before any decoding: requests being prepared, queued or inferred count
        if s.admitted >= st.queue_size + s.batcher.max_batch:
            return _error(503, f"the server is busy ({s.admitted} requests in progress); retry shortly",
                          {"Retry-After": "1"})
        s.admitted += 1
        s.before_inference += 1
        ticket = {"inferred": False}
        try:
            cam = {"focal_px": focal_px, "intrinsics": intrinsics, "focal_35mm": focal_35mm}
            return await _reconstruct(s, image, object, human_mask, object_mask, instances, bbox, object_box,
                                      keypoints, refine or refine_form, answer_type == GLB, includes, return_masks,
                                      ticket, cam)
        except asyncio.TimeoutError:
            return _error(503, f"the request took longer than {st.request_timeout_s:g} s; retry later",
                          {"Retry-After": "5"})
        finally:
            s.admitted -= 1
            if not ticket["inferred"]:
                s.before_inference -= 1
            if s.admitted == 0:
                s.trim_memory()

    async def _reconstruct(s, image, object, human_mask, object_mask, instances, bbox, object_box,
                           keypoints, refine, want_glb, includes, return_masks, ticket, camera=None):
        t0 = time.perf_counter()
        st = s.settings
        deadline = t0 + st.request_timeout_s
        left = lambda: max(0.001, deadline - time.perf_counter())  # noqa: E731
        limit = int(st.max_upload_mb * 1024 * 1024)
        data = await _read(image, "image", limit)
        try:
            object_id = s.bundle.catalog.index(object)
        except UnknownObjectError as e:
            return _error(404, str(e))
        # an empty file part (a form submitted without choosing a mask) means "no mask"
        hm_bytes = (await _read(human_mask, "human_mask", limit) or None) if human_mask is not None else None
        om_bytes = (await _read(object_mask, "object_mask", limit) or None) if object_mask is not None else None
        mode = (refine or st.refine).strip().lower()
        if mode not in MODES:
            return _error(422, f"refine must be one of {'|'.join(MODES)}, got {mode[:40]!r}")
        # decoding and warping take tens of ms on a photo: off the event loop
        prep, masks, mask_info, t_decode = await s.off_loop(
            left(), prepare_inputs, data, hm_bytes, om_bytes, instances, bbox, s.bundle.catalog.names[object_id],
            st.max_megapixels, object_id, s.segmenter, object_box, keypoints, mode in ("pose", "all"),
            st.reduced_decode, camera, s.bundle.preprocessing)
        t_pre = time.perf_counter()
        try:
            out = await asyncio.wait_for(s.batcher.submit(prep.crop, object_id), left())
        except QueueFull as e:
            return _error(503, f"{e}; retry shortly", {"Retry-After": "1"})
        ticket["inferred"] = True
        s.before_inference -= 1
        t_inf = time.perf_counter()
        result = build_result(s.bundle, prep, out, object_id, mask_info)
        await s.off_loop(left(), refine_result, result, prep, masks, mode,
                         landmarks_for_fit(mask_info.get("keypoints"), mask_info.get("person")),
                         mask_info.get("person"))
        t_ref = time.perf_counter()
        answer = result.answer
        glb = None
        if want_glb or "glb" in includes:
            glb = await s.off_loop(left(), result.glb)
        if "vertices" in includes:
            answer["human"]["vertices"] = np.round(result.human_vertices, 5).tolist()
            answer["object"]["vertices"] = np.round(result.object_vertices, 5).tolist()
        if return_masks:
            answer["masks"].update({k: (b64(mask_png(m)) if m is not None else None)
                                    for k, m in zip(("human_png", "object_png"), masks)})
        t_post = time.perf_counter()
        t_ort = min(float(out["_inference_s"]), t_inf - t_pre)
        timings = {"decode": t_decode - t0, "segment": mask_info["segment_ms"] / 1000,
                   "preprocess": t_pre - t_decode - mask_info["segment_ms"] / 1000,
                   "queue_wait": t_inf - t_pre - t_ort, "inference": t_ort,
                   "refine": t_ref - t_inf, "postprocess": t_post - t_ref, "total": t_post - t0}
        for k, v in timings.items():
            s.metrics.stage.labels(k).observe(v)
        answer["timings_ms"] = {k: round(v * 1000, 2) for k, v in timings.items()}
        answer["timings_ms"]["ort_batch"] = out["_batch"]
        if want_glb:
            return Response(glb, media_type="model/gltf-binary",
                            headers={"X-HOITG-Rotation": json.dumps(answer["object"]["rotation"]),
                                     "X-HOITG-Translation": json.dumps(answer["object"]["translation"])})
        if "glb" in includes:
            answer["glb_base64"] = b64(glb)
        return answer

    return app


async def _read(f: UploadFile, what: str, limit: int) -> bytes:
    data = await f.read(limit + 1)
    if len(data) > limit:
        raise InputError(413, f"{what} is larger than {limit / 2**20:g} MB: send a smaller file")
    return data


JSON, GLB = "application/json", "model/gltf-binary"
_OIP_TYPES = {"float32": "FP32", "float16": "FP16", "int64": "INT64", "int32": "INT32", "uint8": "UINT8",
              "bool": "BOOL"}


def oip_metadata(bundle) -> dict:
    """The Open Inference Protocol's model metadata from the bundle's manifest (dynamic axes: -1)."""
    m = bundle.manifest

    def tensors(d):
        return [{"name": k, "datatype": _OIP_TYPES.get(v.get("dtype", "float32"), v.get("dtype", "")).upper(),
                 "shape": [x if isinstance(x, int) else -1 for x in v.get("shape", [])]} for k, v in d.items()]

    return {"name": bundle.name, "versions": [str(m.get("version", __version__))], "platform": "onnxruntime_onnx",
            "inputs": tensors(m.get("inputs", {})), "outputs": tensors(m.get("outputs", {})),
            "parameters": {"config": m.get("config"), "body": m["body"]["model"], "precision": m.get("precision")}}


def oip_model(state) -> dict:
    meta = oip_metadata(state.bundle)
    if state.runtime is not None:
        meta["parameters"]["runtime"] = state.runtime.report.get("chosen")
    return meta


def negotiate(accept: str | None) -> str | None:
    """The answer's type for an Accept header, by q-values (RFC 9110): JSON or GLB, JSON on a
    tie or without a header; None when neither is acceptable (406)."""
    if not accept or not accept.strip():
        return JSON
    best, best_q = None, 0.0
    for cand in (JSON, GLB):
        q = _q_for(accept, cand)
        if q > best_q:
            best, best_q = cand, q
    return best


def _q_for(accept: str, media: str) -> float:
    main, sub_ = media.split("/")
    best, spec = 0.0, -1
    for part in accept.split(","):
        bits = [b.strip() for b in part.split(";")]
        rng = bits[0].lower()
        q = 1.0
        for b in bits[1:]:
            if b.lower().startswith("q="):
                try:
                    q = max(0.0, min(1.0, float(b[2:])))
                except ValueError:
                    q = 0.0
        m, _, sb = rng.partition("/")
        match = 2 if (m, sb) == (main, sub_) else 1 if (m == main and sb == "*") else 0 if rng == "*/*" else -1
        if match > spec:  # the most specific range decides
            spec, best = match, q
    return best if spec >= 0 else 0.0


def _not_ready(s) -> JSONResponse:
    return _error(503, f"not ready: {s.phase}", {"Retry-After": "1"})


def _error(code: int, message: str, headers=None) -> JSONResponse:
    return JSONResponse({"detail": message}, status_code=code, headers=headers)


class JsonFormatter(logging.Formatter):
    """One JSON object a line: time, level, logger, request id, message (and the traceback)."""

    def format(self, record):
        out = {"time": self.formatTime(record, "%Y-%m-%dT%H:%M:%S%z"), "level": record.levelname,
               "logger": record.name, "request_id": getattr(record, "request_id", "-"), "message": record.getMessage()}
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out)


def configure_logging(fmt: str = "text") -> None:
    handler = logging.StreamHandler()
    handler.addFilter(RequestIdFilter())
    handler.setFormatter(JsonFormatter() if fmt == "json" else
                         logging.Formatter("%(asctime)s %(levelname)s %(name)s [%(request_id)s]: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(logging.INFO)


def serve_cli(args) -> int:
    import uvicorn

    overrides = {"export_dir": args.export, "host": args.host, "port": args.port, "threads": args.threads,
                 "max_batch": args.max_batch, "max_wait_ms": args.max_wait_ms, "queue_size": args.queue_size,
                 "segmenter": args.segmenter, "segmenter_config": args.segmenter_config,
                 "refine": getattr(args, "refine", None), "log_format": getattr(args, "log_format", None),
                 "runtime": getattr(args, "runtime", None)}
    if getattr(args, "allow_deviation", False):
        overrides["allow_deviation"] = True
    if args.no_bundled_segmenter:
        overrides["bundled_segmenter"] = False
    if getattr(args, "no_person_model", False):
        overrides["person_model"] = False
    settings = Settings(**{k: v for k, v in overrides.items() if v is not None})
    configure_logging(settings.log_format)
    if settings.malloc_arenas:
        limit_malloc_arenas(settings.malloc_arenas)
    bundle = Bundle.load(settings.export_dir)  # fail fast, with the bundle's own message
    try:  # fail fast on a bad segmenter too; the app uses this chain
        chain = build_chain(bundle, settings.segmenter, settings.segmenter_config, settings.bundled_segmenter,
                            settings.threads, settings.person_model)
    except SegmenterError as e:
        raise SystemExit(f"hoitg serve: {e}")
    # no access log of uvicorn's own: the guard logs each request with its id; no "server" header;
    # on SIGTERM uvicorn stops accepting and lets in-flight requests finish (up to the grace period)
    runtime = None
    if settings.runtime not in ("auto", "ort"):  # an explicit runtime: refuse to start if it deviates
        from hoitg.service.runtime import Runtime as _Runtime, RuntimeDeviates

        try:
            runtime = _Runtime(bundle, settings.threads, runtime=settings.runtime,
                               tolerance_mm=settings.runtime_tolerance_mm, allow_deviation=settings.allow_deviation)
        except (RuntimeDeviates, RuntimeError, ValueError) as e:
            raise SystemExit(f"hoitg serve: {e}")
    uvicorn.run(create_app(settings, bundle, chain, runtime), host=settings.host, port=settings.port, log_level="info",
                access_log=False, server_header=False, timeout_graceful_shutdown=settings.shutdown_grace_s,
                log_config=None)
    return 0
