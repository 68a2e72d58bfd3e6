"""The micro-batcher: concurrent requests share one network call.

Requests wait in a bounded queue; one worker takes up to ``max_batch`` of them (waiting at most
``max_wait_ms`` for the batch to fill, and not at all for a lone request) and runs them in a single
call of the :class:`~hoitg.core.runtime.runtime.Runtime` on a worker thread, off the event loop. A full
queue raises :class:`QueueFull` at once (the route answers 503 with Retry-After). ``submit``
returns ``(outputs, BatchInfo)``: the request's own slice of the outputs, and the batch it rode in.
"""
from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from hoitg.core.runtime.runtime import Runtime

log = logging.getLogger("hoitg.service")


class QueueFull(RuntimeError):
    pass


@dataclass(frozen=True)
class BatchInfo:
    size: int  # requests in the network call
    inference_s: float  # the call's wall time


@dataclass
class _Item:
    crop: np.ndarray
    object_id: int
    future: asyncio.Future


class MicroBatcher:
    def __init__(self, runtime: Runtime, max_batch: int = 4, max_wait_ms: float = 5.0, queue_size: int = 32,
                 on_batch=None, in_progress=None):
        self.runtime = runtime
        self.max_batch = max(1, max_batch)
        self.max_wait = max_wait_ms / 1000.0
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=queue_size)
        self.on_batch = on_batch  # callback(batch_size, seconds)
        # () -> requests in progress (being prepared, queued or inferred): a batch waits to fill only
        # while more are on their way than it holds (a lone request is never kept waiting)
        self.in_progress = in_progress
        self._task = None
        # one thread for every inference (and the warm-up): an engine's per-thread state (OpenVINO's
        # infer requests) is made once, not once per thread of the loop's default pool (measured
        # with openvino-mixed: the first ~7 requests 54-60 ms instead of 43, one per new pool thread)
        self.executor = ThreadPoolExecutor(1, thread_name_prefix="hoitg-inference")

    def start(self):
        self._task = asyncio.get_running_loop().create_task(self._worker())

    async def warmup(self) -> float:
        """One inference on the batcher's own thread (see ``executor``): seconds."""
        return await asyncio.get_running_loop().run_in_executor(self.executor, self.runtime.warmup)

    async def stop(self):
        if self._task:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        self.executor.shutdown(wait=False, cancel_futures=True)

    @property
    def depth(self) -> int:
        return self.queue.qsize()

    async def submit(self, crop: np.ndarray, object_id: int) -> tuple[dict, BatchInfo]:
        fut = asyncio.get_running_loop().create_future()
        try:
            self.queue.put_nowait(_Item(crop, object_id, fut))
        except asyncio.QueueFull:
            raise QueueFull(f"the server is busy: the inference queue is full ({self.queue.maxsize} waiting)")
        return await fut

    async def _worker(self):
        loop = asyncio.get_running_loop()
        while True:
            items = [await self.queue.get()]
            deadline = loop.time() + self.max_wait
            while len(items) < self.max_batch:
                if self.in_progress is not None and self.queue.empty() and self.in_progress() <= len(items):
                    break
                timeout = deadline - loop.time()
                if timeout <= 0:
                    break
                try:
                    items.append(await asyncio.wait_for(self.queue.get(), timeout))
                except asyncio.TimeoutError:
                    break
            items = [i for i in items if not i.future.cancelled()]
            if not items:
                continue
            crops = np.stack([i.crop for i in items])
            ids = np.array([i.object_id for i in items], np.int64)
            t = time.perf_counter()
            try:
                out = await loop.run_in_executor(self.executor, self.runtime.run, crops, ids)
            except Exception as e:  # the request fails, the server stays up
                log.exception("inference failed")
                for i in items:
                    if not i.future.done():
                        i.future.set_exception(e)
                continue
            dt = time.perf_counter() - t
            if self.on_batch:
                self.on_batch(len(items), dt)
            info = BatchInfo(len(items), dt)
            for k, i in enumerate(items):
                if not i.future.done():
                    i.future.set_result(({name: v[k] for name, v in out.items()}, info))
