"""The inference runtime: one onnxruntime session on a bundle, and a micro-batcher.

Concurrent requests wait in a bounded queue; one worker takes up to ``max_batch``
of them (waiting at most ``max_wait_ms`` for the batch to fill) and runs them in a
single ORT call on a worker thread, off the event loop. A full queue raises
:class:`QueueFull` at once (the route answers 503 with Retry-After).
"""
from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass

import numpy as np

from hoitg.core.bundle import Bundle

log = logging.getLogger("hoitg.service")


class QueueFull(RuntimeError):
    pass


class Runtime:
    """A bundle and its ORT session; ``run`` takes stacked numpy inputs."""

    def __init__(self, bundle: Bundle, threads: int = 0, providers=None):
        import onnxruntime as ort

        self.bundle = bundle
        so = ort.SessionOptions()
        if threads:
            so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(str(bundle.onnx_path), so,
                                            providers=providers or ["CPUExecutionProvider"])
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.keypoints = bundle.catalog.keypoints_array()
        self.graphs = bundle.catalog.graphs_array()

    def feeds(self, crops: np.ndarray, object_ids: np.ndarray) -> dict:
        ids = np.asarray(object_ids, np.int64)
        return {"image": np.ascontiguousarray(crops, np.float32), "object_id": ids,
                "object_keypoints": self.keypoints[ids], "object_adjacency": self.graphs[ids]}

    def run(self, crops: np.ndarray, object_ids: np.ndarray) -> dict:
        outs = self.session.run(self.output_names, self.feeds(crops, object_ids))
        return dict(zip(self.output_names, outs))

    def warmup(self) -> float:
        t = time.perf_counter()
        self.run(np.zeros((1, 5, 512, 512), np.float32), np.zeros(1, np.int64))
        return time.perf_counter() - t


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

    def start(self):
        self._task = asyncio.get_running_loop().create_task(self._worker())

    async def stop(self):
        if self._task:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass

    @property
    def depth(self) -> int:
        return self.queue.qsize()

    async def submit(self, crop: np.ndarray, object_id: int) -> dict:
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
                out = await loop.run_in_executor(None, self.runtime.run, crops, ids)
            except Exception as e:  # the request fails, the server stays up
                log.exception("inference failed")
                for i in items:
                    if not i.future.done():
                        i.future.set_exception(e)
                continue
            dt = time.perf_counter() - t
            if self.on_batch:
                self.on_batch(len(items), dt)
            for k, i in enumerate(items):
                if not i.future.done():
                    i.future.set_result({name: v[k] for name, v in out.items()} | {"_inference_s": dt,
                                                                                   "_batch": len(items)})
