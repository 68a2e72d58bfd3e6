"""The FastAPI app: thin routes over a Runtime created once at start-up.

Endpoints: POST /v1/reconstruct, GET /v1/objects, /healthz (alive), /readyz (bundle
loaded and warmed up), /metrics (Prometheus), /docs (OpenAPI), / (web page).
Errors are JSON ``{"detail": "..."}`` with a message a person can act on.
"""
from __future__ import annotations

import asyncio
import json
import logging
import time
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
from fastapi import Depends, FastAPI, File, Form, Query, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from hoitg import __version__
from hoitg.core.bundle import Bundle
from hoitg.core.catalog import UnknownObjectError
from hoitg.service.preprocess import InputError, prepare_inputs
from hoitg.service.refine import MODES, landmarks_for_fit, parse_keypoints, refine_result
from hoitg.service.segment import SegmenterError, build_chain
from hoitg.service.results import b64, build_result, mask_png, model_info
from hoitg.service.runtime import MicroBatcher, QueueFull, Runtime
from hoitg.service.settings import Settings

log = logging.getLogger("hoitg.service")
STATIC = Path(__file__).resolve().parent / "static"
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1, 1.5, 2, 3, 5, 10, 30)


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


class ObjectInfo(BaseModel):
    name: str
    id: int
    keypoints: list[list[float]]
    extents_m: list[float]
    vertex_count: int


def create_app(settings: Settings | None = None, bundle: Bundle | None = None, segmenter=None) -> FastAPI:
    """The app; ``bundle`` (already loaded and verified) and ``segmenter`` (its MaskChain, already
    built from the settings) save loading them again at start-up."""
    settings = settings or Settings()
    state = State(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        state.bundle = bundle or Bundle.load(settings.export_dir)
        state.runtime = Runtime(state.bundle, settings.threads)
        state.segmenter = segmenter if segmenter is not None else build_chain(
            state.bundle, settings.segmenter, settings.segmenter_config, settings.bundled_segmenter, settings.threads,
            settings.person_model)
        m = state.metrics

        def on_batch(n, dt):
            m.batch.observe(n)

        state.batcher = MicroBatcher(state.runtime, settings.max_batch, settings.max_wait_ms, settings.queue_size,
                                     on_batch)
        state.batcher.start()
        if settings.warmup:
            dt = await asyncio.get_running_loop().run_in_executor(None, state.runtime.warmup)
            log.info("warm-up inference: %.0f ms", dt * 1000)
        state.ready = True
        log.info("serving %s (%s, %d objects) from %s", state.bundle.name, state.bundle.manifest["config"],
                 len(state.bundle.catalog), state.bundle.root)
        yield
        state.ready = False
        await state.batcher.stop()

    app = FastAPI(title="HOI-TG", version=__version__, lifespan=lifespan,
                  description="3D human-object interaction from one image: human mesh, object R and T, GLB.")
    app.state.hoitg = state

    def get_state() -> State:
        return state

    @app.middleware("http")
    async def count(request: Request, call_next):
        t = time.perf_counter()
        path = request.url.path
        endpoint = path if path in ("/v1/reconstruct", "/v1/objects", "/healthz", "/readyz", "/metrics", "/") else "other"
        limit = settings.max_upload_mb * 1024 * 1024
        cl = request.headers.get("content-length")
        if endpoint == "/v1/reconstruct" and cl and cl.isdigit() and int(cl) > limit + 64 * 1024:
            response = _error(413, f"the upload is {int(cl) / 2**20:.1f} MB; the limit is {settings.max_upload_mb:g} MB")
        else:
            response = await call_next(request)
        state.metrics.requests.labels(endpoint, str(response.status_code)).inc()
        state.metrics.latency.labels(endpoint).observe(time.perf_counter() - t)
        if response.status_code >= 400:
            state.metrics.errors.labels(str(response.status_code)).inc()
        return response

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

    @app.get("/healthz", summary="liveness: the process answers")
    async def healthz():
        return {"status": "alive"}

    @app.get("/readyz", summary="readiness: bundle loaded and warm-up inference done")
    async def readyz(s: State = Depends(get_state)):
        if not s.ready:
            return _error(503, "not ready: the bundle is loading or warming up", {"Retry-After": "1"})
        pm = s.bundle.manifest.get("person_model") if (s.segmenter and s.segmenter.person_model) else None
        return {"status": "ready", "model": model_info(s.bundle), "queue_depth": s.batcher.depth,
                "segmenters": s.segmenter.names if s.segmenter else [],
                "person_model": None if pm is None else {
                    "kind": pm["kind"], "mediapipe_version": pm["mediapipe_version"], "licence": pm["licence"],
                    "files": pm["files"]}}

    @app.get("/metrics", summary="Prometheus metrics")
    async def metrics(s: State = Depends(get_state)):
        s.metrics.queue.set(s.batcher.depth if s.batcher else 0)
        return Response(generate_latest(s.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/objects", response_model=list[ObjectInfo], summary="the object catalog")
    async def objects(s: State = Depends(get_state)):
        return [ObjectInfo(name=o.name, id=i, keypoints=np.round(o.keypoints, 6).tolist(),
                           extents_m=[round(e, 4) for e in o.extents], vertex_count=len(o.vertices))
                for i, o in enumerate(s.bundle.catalog.objects)]

    @app.get("/", include_in_schema=False)
    async def index():
        return FileResponse(STATIC / "index.html")

    @app.post("/v1/reconstruct", summary="reconstruct the human and the object from one image",
              responses={200: {"content": {"application/json": {}, "model/gltf-binary": {}}}})
    async def reconstruct(
        request: Request,
        image: Annotated[UploadFile, File(description="JPEG or PNG photo")],
        object: Annotated[str, Form(description="catalog name (e.g. chairblack) or id")],
        human_mask: Annotated[Optional[UploadFile], File(description="mask of the person, image-sized")] = None,
        object_mask: Annotated[Optional[UploadFile], File(description="mask of the object, image-sized")] = None,
        instances: Annotated[Optional[str], Form(description="Detectron2/COCO-style instances JSON")] = None,
        bbox: Annotated[Optional[str], Form(description="[x, y, w, h] of the interaction region")] = None,
        object_box: Annotated[Optional[str], Form(description="[x, y, w, h] around the object: its mask is cut "
                                                              "out of the box by GrabCut when no object mask is sent")] = None,
        keypoints: Annotated[Optional[str], Form(description="the person's 2D landmarks, JSON [[x, y, score], ...]: "
                                                             "17 (COCO) or 33 (BlazePose) rows, photo px")] = None,
        refine_form: Annotated[Optional[str], Form(alias="refine", description="none|object|human|all")] = None,
        refine: Annotated[Optional[str], Query(description="fit the answer to the masks after the network: "
                                                           "none|object|human|all (default: the server's)")] = None,
        format: Annotated[Optional[str], Query(pattern="^(json|glb)$")] = None,
        include: Annotated[Optional[str], Query(description="'glb' embeds the GLB (base64) in the JSON")] = None,
        return_masks: Annotated[bool, Query(description="return the masks used, as base64 PNG")] = False,
        s: State = Depends(get_state),
    ):
        if not s.ready:
            return _error(503, "not ready yet", {"Retry-After": "1"})
        t0 = time.perf_counter()
        st = s.settings
        limit = int(st.max_upload_mb * 1024 * 1024)
        data = await _read(image, "image", limit)
        try:
            object_id = s.bundle.catalog.index(object)
        except UnknownObjectError as e:
            return _error(404, str(e))
        # an empty file part (a form submitted without choosing a mask) means "no mask"
        hm_bytes = (await _read(human_mask, "human_mask", limit) or None) if human_mask is not None else None
        om_bytes = (await _read(object_mask, "object_mask", limit) or None) if object_mask is not None else None
        # decoding and warping take tens of ms on a photo: off the event loop
        mode = (refine or refine_form or st.refine).strip().lower()
        if mode not in MODES:
            return _error(422, f"refine must be one of {'|'.join(MODES)}, got {mode!r}")
        prep, masks, mask_info, t_decode = await run_in_threadpool(
            prepare_inputs, data, hm_bytes, om_bytes, instances, bbox, s.bundle.catalog.names[object_id],
            st.max_megapixels, object_id, s.segmenter, object_box)
        try:
            kps = parse_keypoints(keypoints, (prep.image_size[1], prep.image_size[0]))
        except ValueError as e:
            return _error(422, str(e))
        t_pre = time.perf_counter()
        try:
            out = await asyncio.wait_for(s.batcher.submit(prep.crop, object_id), st.request_timeout_s)
        except QueueFull as e:
            return _error(503, f"{e}; retry shortly", {"Retry-After": "1"})
        except asyncio.TimeoutError:
            return _error(503, f"inference took longer than {st.request_timeout_s:g} s; retry later", {"Retry-After": "5"})
        t_inf = time.perf_counter()
        result = build_result(s.bundle, prep, out, object_id, mask_info)
        await run_in_threadpool(refine_result, result, prep, masks, mode,
                                landmarks_for_fit(kps, mask_info.get("person")))
        t_ref = time.perf_counter()
        answer = result.answer
        want_glb = format == "glb" or (format is None and "model/gltf-binary" in request.headers.get("accept", ""))
        glb = None
        if want_glb or include == "glb":
            glb = result.glb()
        if return_masks:
            answer["masks"].update({k: (b64(mask_png(m)) if m is not None else None)
                                    for k, m in zip(("human_png", "object_png"), masks)})
        t_post = time.perf_counter()
        timings = {"decode": t_decode - t0, "segment": mask_info["segment_ms"] / 1000,
                   "preprocess": t_pre - t_decode - mask_info["segment_ms"] / 1000, "inference": t_inf - t_pre,
                   "refine": t_ref - t_inf, "postprocess": t_post - t_ref, "total": t_post - t0}
        for k, v in timings.items():
            s.metrics.stage.labels(k).observe(v)
        answer["timings_ms"] = {k: round(v * 1000, 2) for k, v in timings.items()}
        answer["timings_ms"]["ort_batch"] = out["_batch"]
        if want_glb:
            return Response(glb, media_type="model/gltf-binary",
                            headers={"X-HOITG-Rotation": json.dumps(answer["object"]["rotation"]),
                                     "X-HOITG-Translation": json.dumps(answer["object"]["translation"])})
        if include == "glb":
            answer["glb_base64"] = b64(glb)
        return answer

    return app


async def _read(f: UploadFile, what: str, limit: int) -> bytes:
    data = await f.read(limit + 1)
    if len(data) > limit:
        raise InputError(413, f"{what} is larger than {limit / 2**20:g} MB: send a smaller file")
    return data


def _error(code: int, message: str, headers=None) -> JSONResponse:
    return JSONResponse({"detail": message}, status_code=code, headers=headers)


def serve_cli(args) -> int:
    import uvicorn

    overrides = {"export_dir": args.export, "host": args.host, "port": args.port, "threads": args.threads,
                 "max_batch": args.max_batch, "max_wait_ms": args.max_wait_ms, "queue_size": args.queue_size,
                 "segmenter": args.segmenter, "segmenter_config": args.segmenter_config,
                 "refine": getattr(args, "refine", None)}
    if args.no_bundled_segmenter:
        overrides["bundled_segmenter"] = False
    if getattr(args, "no_person_model", False):
        overrides["person_model"] = False
    settings = Settings(**{k: v for k, v in overrides.items() if v is not None})
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    bundle = Bundle.load(settings.export_dir)  # fail fast, with the bundle's own message
    try:  # fail fast on a bad segmenter too; the app uses this chain
        chain = build_chain(bundle, settings.segmenter, settings.segmenter_config, settings.bundled_segmenter,
                            settings.threads, settings.person_model)
    except SegmenterError as e:
        raise SystemExit(f"hoitg serve: {e}")
    uvicorn.run(create_app(settings, bundle, chain), host=settings.host, port=settings.port, log_level="info")
    return 0
