"""The FastAPI app: the routes (service/routers/, one module per resource) over a State made once at
start-up (service/state.py), behind the guard (request id, API key, body limit).

Endpoints: POST /v1/reconstruct, GET /v1/objects, /v1/objects/{name}/mesh, /v1/body/faces, /healthz
(alive), /readyz (bundle loaded and warmed up), /metrics (Prometheus), /v2/... (Open Inference
Protocol health and metadata), /docs (OpenAPI), / (web page). Errors are JSON ``{"detail": "..."}``
with a message a person can act on.
"""
from __future__ import annotations

import asyncio
import functools
import json
import logging
import re
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from pydantic import ValidationError
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from hoitg import __version__
from hoitg.core.bundle.bundle import Bundle
from hoitg.core.common.errors import InputError, SegmenterError
from hoitg.core.fit.refine import MODES as REFINE_MODES
from hoitg.core.runtime.runtime import RUNTIMES, Runtime
from hoitg.core.masks.segment import build_chain
from hoitg.service.batcher import MicroBatcher
from hoitg.service.guard import Guard, RequestIdFilter, error_key, request_id
from hoitg.service.http import error
from hoitg.service.routers import health, metrics, objects, reconstruct, v2
from hoitg.service.settings import Settings
from hoitg.service.state import State, limit_malloc_arenas

log = logging.getLogger("hoitg.service")
STATIC = Path(__file__).resolve().parent / "static"


def mount_docs(app: FastAPI) -> None:
    """Swagger UI 5 at /docs (it reads OpenAPI 3.1, which FastAPI writes) from files shipped in the wheel
    (service/static/swagger/, swagger-ui-dist, Apache-2.0; scripts/build_web_vendor.sh rebuilds them), not a
    CDN: the page works offline."""
    from fastapi.openapi.docs import get_swagger_ui_html

    app.mount("/docs-assets", StaticFiles(directory=STATIC / "swagger"), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def docs():
        return get_swagger_ui_html(openapi_url=app.openapi_url, title="HOI-TG API",
                                   swagger_js_url="/docs-assets/swagger-ui-bundle.js",
                                   swagger_css_url="/docs-assets/swagger-ui.css",
                                   swagger_favicon_url="/docs-assets/favicon-32x32.png")


def header_timeout_protocol(timeout_s: float):
    """uvicorn's h11 protocol with a deadline on the request's headers: a connection that opens (or, between
    requests, starts sending) and has not completed its headers ``timeout_s`` later is closed (uvicorn's own
    keep-alive timeout only covers a connection that sends nothing). The body's deadline is the Guard's."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class HeaderTimeoutH11(H11Protocol):
        _header_timer = None

        def _arm(self):
            if self._header_timer is None and (self.cycle is None or self.cycle.response_complete):
                self._header_timer = self.loop.call_later(timeout_s, self._headers_too_slow)

        def _disarm(self):
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _headers_too_slow(self):
            self._header_timer = None
            if (self.cycle is None or self.cycle.response_complete) and not self.transport.is_closing():
                logging.getLogger("hoitg.access").info("closed a connection whose request headers took over %g s",
                                                       timeout_s)
                self.transport.close()

        def connection_made(self, transport):
            super().connection_made(transport)
            self._arm()

        def data_received(self, data):
            self._arm()  # bytes of a next request's headers (after a keep-alive wait) start the clock
            super().data_received(data)
            if self.cycle is not None and not self.cycle.response_complete:
                self._disarm()  # the headers are in: a request runs

        def connection_lost(self, exc):
            self._disarm()
            super().connection_lost(exc)

    return HeaderTimeoutH11


def declare_api_key(app: FastAPI) -> None:
    """The OpenAPI document declares the key (header ``X-API-Key`` or a bearer token) on every API path, so
    that /docs shows 'Authorize' and generated clients send it; the open paths (``hoitg.service.guard``)
    need none."""
    from fastapi.openapi.utils import get_openapi

    from hoitg.service.guard import is_open

    def openapi():
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            doc.setdefault("components", {})["securitySchemes"] = {
                "ApiKey": {"type": "apiKey", "in": "header", "name": "X-API-Key"},
                "Bearer": {"type": "http", "scheme": "bearer"}}
            for path, ops in doc.get("paths", {}).items():
                for op in ops.values():
                    if isinstance(op, dict):
                        op["security"] = [] if is_open(path) else [{"ApiKey": []}, {"Bearer": []}]
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi


async def _start_up(state: State, settings: Settings, bundle, segmenter, runtime) -> None:
    """Load, build and warm up in the background: the port is open from the start and /readyz answers 503
    until this ends (or says why it failed). ``bundle``, ``segmenter``, ``runtime``: given ones are used."""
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
                dt = await state.batcher.warmup()
            log.info("warm-up inference: %.0f ms", dt * 1000)
        state.metrics.model.info({
            "model": state.bundle.name, "version": str(state.bundle.manifest.get("version", __version__)),
            "runtime": str(getattr(state.runtime, "report", {}).get("chosen", settings.runtime)),
            "precision": str(state.bundle.spec.precision), "config": str(state.bundle.spec.config),
            "body": str(state.bundle.spec.body.model), "server": __version__})
        state.ready = True
        state.phase = "ready"
        log.info("serving %s (%s, %d objects) from %s", state.bundle.name, state.bundle.manifest["config"],
                 len(state.bundle.catalog), state.bundle.root)
    except Exception as e:  # the process stays up and /readyz says why
        state.error = f"{type(e).__name__}: {e}"
        state.phase = "failed"
        log.exception("start-up failed")


def create_app(settings: Settings | None = None, bundle: Bundle | None = None, segmenter=None,
               runtime=None) -> FastAPI:
    """The app; ``bundle`` (already loaded and verified) and ``segmenter`` (its MaskChain, already
    built from the settings) save loading them again at start-up."""
    settings = settings or Settings()
    state = State(settings)
    keep_uploads_in_memory(settings.max_upload_mb)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        task = asyncio.get_running_loop().create_task(_start_up(state, settings, bundle, segmenter, runtime))
        yield
        state.ready = False
        task.cancel()
        if state.batcher is not None:
            await state.batcher.stop()
        state.close()

    app = FastAPI(title="HOI-TG", version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None,
                  generate_unique_id_function=lambda route: route.name,  # operation ids: the handlers' names
                  description="3D human-object interaction from one image: human mesh, object R and T, GLB.")
    mount_docs(app)
    app.state.hoitg = state  # read by hoitg.service.state.get_state
    for r in (health.router, metrics.router, objects.router, reconstruct.router, v2.router):
        app.include_router(r)
    _add_middleware(app, state, settings)
    _add_error_handlers(app)

    @app.get("/", include_in_schema=False)
    async def index():
        return FileResponse(STATIC / "index.html")

    @app.get("/favicon.ico", include_in_schema=False)
    async def favicon():
        return FileResponse(STATIC / "favicon.svg", media_type="image/svg+xml")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")  # the page's scripts (vendor/)
    return app


def keep_uploads_in_memory(max_upload_mb: float) -> None:
    """Starlette spools an uploaded file over 1 MB to a temporary file on disk, and the handler reads it back
    whole: a 12 MP JPEG cost 8 ms more to parse that way, a 48 MP one 42 ms (docs/BENCHMARKS.md, session 15).
    The Guard refuses a body over the upload limit before it is parsed, so files up to that limit stay in
    memory (the handler holds their bytes anyway)."""
    from starlette.formparsers import MultiPartParser

    MultiPartParser.spool_max_size = max(MultiPartParser.spool_max_size, int(max_upload_mb * 2**20))


def _add_middleware(app: FastAPI, state: State, settings: Settings) -> None:
    """The Guard (request id, API key, body limit, admission, the request metrics by route template) and,
    where origins are set, CORS outside it; the API key's OpenAPI declaration."""

    @functools.lru_cache(maxsize=1)
    def templates():
        """(regex, template) of every path served: the API's (from the OpenAPI document) and the app's own
        (the page, /docs, the static mounts)."""
        from starlette.routing import compile_path

        out = [(compile_path(p)[0], p) for p in app.openapi().get("paths", {})]
        return out + [(r.path_regex, r.path or "/") for r in app.router.routes if hasattr(r, "path_regex")]

    @functools.lru_cache(maxsize=4096)  # paths are the client's to choose: bounded
    def endpoint_of(path):
        """The metrics' endpoint label: the route's template (``/v2/models/{name}``; ``/static`` for the files
        under it), else "other" (a path no route serves)."""
        return next((t for regex, t in templates() if regex.match(path)), "other")

    def on_answer(path, code, seconds):
        state.metrics.in_flight.dec()
        if code == 499:  # the client left mid-upload: hoitg_client_disconnects_total, not an error answer
            return
        endpoint = endpoint_of(path)
        state.metrics.requests.labels(endpoint, str(code)).inc()
        state.metrics.latency.labels(endpoint).observe(seconds)
        if code >= 400:
            state.metrics.errors.labels(str(code)).inc()

    app.add_middleware(Guard, max_body_bytes=int(settings.max_upload_mb * 2**20) + 64 * 1024,
                       drain_bytes=int(settings.drain_mb * 2**20), api_key=settings.api_key, on_answer=on_answer,
                       body_timeout_s=settings.body_timeout_s,
                       on_disconnect=lambda path: state.metrics.disconnects.labels(endpoint_of(path)).inc(),
                       busy=state.busy, on_start=state.metrics.in_flight.inc)
    if settings.cors_origins.strip():  # added last: the outermost layer, so preflights and 401s get CORS
        from starlette.middleware.cors import CORSMiddleware

        origins = [o.strip() for o in settings.cors_origins.split(",") if o.strip()]
        app.add_middleware(CORSMiddleware, allow_origins=origins, allow_methods=["GET", "POST", "HEAD"],
                           allow_headers=["*"], expose_headers=["X-Request-ID", "X-HOITG-Rotation",
                                                                "X-HOITG-Translation"])
    if settings.api_key:
        declare_api_key(app)


def _add_error_handlers(app: FastAPI) -> None:
    """Every error as JSON in its path's shape: ``{"error"}`` on /v2 (the Open Inference Protocol's), else
    ``{"detail"}``; an unexpected one logged with the request id, which the 500 names."""

    def answer_error(request, status: int, message: str, headers=None):
        return error(status, message, headers, error_key(request.url.path))

    @app.exception_handler(Exception)
    async def unexpected(request, exc: Exception):
        rid = request.scope.get("hoitg.request_id") or request_id.get()
        log.error("unexpected error in %s %s (request %s)", request.method, request.url.path, rid,
                  exc_info=(type(exc), exc, exc.__traceback__))
        return answer_error(request, 500, f"internal error (request id {rid}): the server logged it; please report "
                                          "it with this id", {"X-Request-ID": rid, "X-Content-Type-Options": "nosniff"})

    @app.exception_handler(InputError)
    async def input_error(request, exc: InputError):
        return answer_error(request, exc.status, exc.message)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request, exc: RequestValidationError):
        parts = []
        for e in exc.errors():
            loc = ".".join(str(x) for x in e.get("loc", []) if x not in ("body", "query"))
            parts.append(f"{loc}: {e.get('msg')}")
        return answer_error(request, 422, "; ".join(parts) or "invalid request")

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request, exc: StarletteHTTPException):
        return answer_error(request, exc.status_code, str(exc.detail), exc.headers)


class JsonFormatter(logging.Formatter):
    """One JSON object a line: time, level, logger, request id, message (and the traceback)."""

    def format(self, record):
        out = {"time": self.formatTime(record, "%Y-%m-%dT%H:%M:%S%z"), "level": record.levelname,
               "logger": record.name, "request_id": getattr(record, "request_id", "-"), "message": record.getMessage()}
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out)


_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f\x85\u2028\u2029]")


def escape_controls(text: str) -> str:
    """Control characters (a CR or LF inside a percent-decoded path, an escape sequence) written as ``\\xNN``
    / ``\\uNNNN``: a request cannot forge or hide a log line. A traceback's own line breaks are kept."""
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}" if ord(m.group()) < 256 else f"\\u{ord(m.group()):04x}",
                        text)


class TextFormatter(logging.Formatter):
    """One line a record (``time level logger [request id]: message``), its message escaped
    (``escape_controls``); a traceback follows on its own lines."""

    def __init__(self):
        super().__init__("%(asctime)s %(levelname)s %(name)s [%(request_id)s]: %(message)s")

    def formatMessage(self, record):
        record.message = escape_controls(record.message).replace("\n", "\\n")
        return super().formatMessage(record)


def configure_logging(fmt: str = "text") -> None:
    handler = logging.StreamHandler()
    handler.addFilter(RequestIdFilter())
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(logging.INFO)


def serve_arguments(p) -> None:
    """``hoitg serve``'s flags (hoitg/cli.py lists the command)."""
    from hoitg.core.common.cli_args import seg_args

    p.add_argument("--export", help="bundle folder (default: the bundled exports/default)")
    p.add_argument("--host", help="bind address (default 127.0.0.1; HOITG_HOST)")
    p.add_argument("--port", type=int, help="port (default 8000; HOITG_PORT)")
    p.add_argument("--threads", type=int, help="onnxruntime intra-op threads")
    p.add_argument("--max-batch", type=int, help="largest micro-batch of crops per inference call (default 4; HOITG_MAX_BATCH)")
    p.add_argument("--max-wait-ms", type=float, help="how long a batch waits to fill, ms (default 5; HOITG_MAX_WAIT_MS)")
    p.add_argument("--queue-size", type=int, help="requests that may wait for inference before 503s (default 32; HOITG_QUEUE_SIZE)")
    p.add_argument("--refine", choices=list(REFINE_MODES),
                   help="default refinement of answers (HOITG_REFINE; a request's refine overrides it): all")
    p.add_argument("--log-format", choices=["text", "json"], help="log lines as text or one JSON object each "
                   "(HOITG_LOG_FORMAT; default text)")
    p.add_argument("--runtime", choices=list(RUNTIMES),
                   help="inference runtime (HOITG_RUNTIME; default auto: the fastest here within 1 mm of "
                        "onnxruntime fp32 on the bundle's probe inputs, reported in /readyz)")
    p.add_argument("--allow-deviation", action="store_true",
                   help="run an explicit --runtime even when it deviates from onnxruntime fp32 beyond the tolerance")
    seg_args(p)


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
    try:
        settings = Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as e:  # a bad setting stops the start, with what is wrong (never a 422 per request)
        import sys

        for err in e.errors():
            name = ".".join(str(x) for x in err["loc"])
            print(f"hoitg serve: bad setting {name} (HOITG_{name.upper()}): {err['msg']}", file=sys.stderr)
        return 2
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
        from hoitg.core.runtime.runtime import RuntimeDeviates

        try:
            runtime = Runtime(bundle, settings.threads, runtime=settings.runtime,
                              tolerance_mm=settings.runtime_tolerance_mm, allow_deviation=settings.allow_deviation)
        except (RuntimeDeviates, RuntimeError, ValueError) as e:
            raise SystemExit(f"hoitg serve: {e}")
    uvicorn.run(create_app(settings, bundle, chain, runtime), host=settings.host, port=settings.port, log_level="info",
                access_log=False, server_header=False, timeout_graceful_shutdown=settings.shutdown_grace_s,
                log_config=None, http=header_timeout_protocol(settings.header_timeout_s))
    return 0
