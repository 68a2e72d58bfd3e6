"""/metrics: Prometheus text (requests, latency by endpoint and by stage, batch sizes, queue depth,
errors, the process and the interpreter)."""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from hoitg.service.http import error_responses
from hoitg.service.state import StateDep

router = APIRouter(tags=["metrics"])


@router.get("/metrics", summary="Prometheus metrics", response_class=Response,
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}},
                             "description": "Prometheus text exposition format"}, **error_responses(401, 500)})
async def metrics(s: StateDep):
    s.metrics.queue.set(s.batcher.depth if s.batcher else 0)
    return Response(generate_latest(s.metrics.registry), media_type=CONTENT_TYPE_LATEST)
