"""Liveness and readiness: /healthz (the process answers), /readyz (bundle loaded, runtime chosen,
warm-up done; 503 with the start-up step until then)."""
from __future__ import annotations

from fastapi import APIRouter

from hoitg.core.answer.results import model_info
from hoitg.service import schemas as S
from hoitg.service.http import error, error_responses, get_and_head, not_ready
from hoitg.service.state import StateDep

router = APIRouter(tags=["health"])


@get_and_head(router, "/healthz", summary="liveness: the process answers", response_model=S.Health,
            responses=error_responses(500))
async def healthz():
    return {"status": "alive"}


@get_and_head(router, "/readyz", summary="readiness: bundle loaded and warm-up inference done",
                  response_model=S.Ready,
            responses=error_responses(500, 503))
async def readyz(s: StateDep):
    if not s.ready:
        if s.error:
            return error(503, f"not ready: start-up failed ({s.error}); see the server's log", {"Retry-After": "30"})
        return not_ready(s)
    pm = s.bundle.manifest.get("person_model") if (s.segmenter and s.segmenter.person_model) else None
    return {"status": "ready", "model": model_info(s.bundle), "queue_depth": s.batcher.depth,
            "runtime": s.runtime.report,
            "segmenters": s.segmenter.names if s.segmenter else [],
            "person_model": None if pm is None else {
                "kind": pm["kind"], "mediapipe_version": pm["mediapipe_version"], "licence": pm["licence"],
                "files": pm["files"]}}
