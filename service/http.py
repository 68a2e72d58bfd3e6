"""Answers shared by the routes: the JSON error body, the documented error codes, content
negotiation between JSON and GLB."""
from __future__ import annotations

from fastapi.responses import JSONResponse
from pydantic import BaseModel


class ErrorBody(BaseModel):
    """Every error answer: what was wrong and what to do."""
    detail: str


class V2ErrorBody(BaseModel):
    """Every error answer on /v2 (the Open Inference Protocol's shape): what was wrong and what to do."""
    error: str


def error_responses(*codes: int, v2: bool = False) -> dict:
    why = {400: "the upload could not be read (empty, corrupt or truncated)",
           401: "an API key is needed (HOITG_API_KEY is set)", 404: "unknown object name or id",
           406: "the Accept header allows neither application/json nor model/gltf-binary",
           408: "the upload stalled (no data for HOITG_BODY_TIMEOUT_S)",
           413: "the upload or the image is too large", 415: "the image is not a JPEG or PNG",
           422: "a field is malformed or out of bounds (the message names it)",
           500: "an unexpected error; the message has the request id to report",
           503: "not ready yet, busy, or the request ran out of time (see Retry-After)"}
    return {c: {"model": V2ErrorBody if v2 else ErrorBody, "description": why[c]} for c in codes}


def not_ready(s) -> JSONResponse:
    return error(503, f"not ready: {s.phase}", {"Retry-After": "1"})


def error(code: int, message: str, headers=None, key: str = "detail") -> JSONResponse:
    """The JSON error answer: ``{"detail": message}``, or ``{"error": ...}`` with ``key="error"`` (/v2)."""
    return JSONResponse({key: message}, status_code=code, headers=headers)


JSON, GLB = "application/json", "model/gltf-binary"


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


def get_and_head(router, path: str, **kw):
    """A GET route that answers HEAD too (probes that use it), listed once in the OpenAPI document (one
    operation id, no duplicate)."""
    def register(fn):
        router.head(path, include_in_schema=False, response_model=kw.get("response_model"))(fn)
        return router.get(path, **kw)(fn)
    return register
