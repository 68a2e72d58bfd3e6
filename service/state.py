"""The server's state (bundle, runtime, batcher, mask chain, metrics) and the dependency that
hands it to the routes: ``get_state`` reads ``app.state.hoitg``; tests override it with
``app.dependency_overrides[get_state]``."""
from __future__ import annotations

import asyncio
import contextvars
import functools
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Annotated

from fastapi import Depends, Request
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from hoitg.core.bundle.bundle import Bundle
from hoitg.core.runtime.runtime import Runtime
from hoitg.service.batcher import MicroBatcher
from hoitg.service.settings import Settings

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1, 1.5, 2, 3, 5, 10, 30)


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
        self.in_flight = Gauge("hoitg_requests_in_flight", "HTTP requests being served now", registry=r)
        from prometheus_client import Info

        # which model this server answers with: hoitg_model_info{model,version,runtime,precision,...} 1
        self.model = Info("hoitg_model", "the served bundle and the runtime chosen for it", registry=r)
        self.disconnects = Counter("hoitg_client_disconnects", "clients that disconnected before their upload "
                                   "was complete (no answer; not counted in hoitg_errors)", ["endpoint"], registry=r)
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
        self.segmenter = None  # a hoitg.core.masks.segment.MaskChain
        self.ready = False
        self.error: str | None = None
        self.phase = "starting"
        self.admitted = 0  # /v1/reconstruct requests between admission and their answer
        self.before_inference = 0  # of those, the ones not yet through the network
        # request work (decoding, masks, refinement, GLB) runs here, apart from the inference thread,
        # so a deadline can give up on it (the thread finishes its bounded step; the answer is a 503)
        self._trimmed = 0.0
        self._reconstructor = None
        self.pool = ThreadPoolExecutor(max(2, settings.max_batch + 2), thread_name_prefix="hoitg-request")

    @property
    def reconstructor(self):
        """The request's path (hoitg.core.reconstructor.Reconstructor) over this server's bundle, mask chain and
        settings; the network runs in the micro-batcher between its two halves. Made at the first request, once
        start-up has set the three."""
        if self._reconstructor is None:
            from hoitg.core.reconstructor import Reconstructor

            st = self.settings
            self._reconstructor = Reconstructor(self.bundle, self.runtime, self.segmenter, st.refine, st.max_megapixels,
                                                st.reduced_decode)
        return self._reconstructor

    def close(self) -> None:
        """At shutdown: the request pool and the Reconstructor's decoding threads."""
        if self._reconstructor is not None:
            self._reconstructor.close()
        self.pool.shutdown(wait=False, cancel_futures=True)

    def busy(self) -> str | None:
        """Why another /v1/reconstruct cannot be taken now (the admission limit, checked by the Guard before the
        upload is read and again by the handler), else None."""
        if self.batcher is None or self.admitted < self.settings.queue_size + self.batcher.max_batch:
            return None
        return f"the server is busy ({self.admitted} requests in progress); retry shortly"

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


def get_state(request: Request) -> State:
    """The app's :class:`State` (a dependency of every route that needs the model)."""
    return request.app.state.hoitg


StateDep = Annotated[State, Depends(get_state)]
