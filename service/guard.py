"""The outermost layer of the app (pure ASGI): request ids, the API key, the body limit,
security headers, and one count per answer.

- ``X-Request-ID``: taken from the request when it is a short token (letters, digits,
  ``-_.:``; at most 128 characters), else generated; on every answer and, through
  :data:`request_id`, on every log line the request causes.
- ``HOITG_API_KEY``: when set, every path but the health probes needs ``X-API-Key: <key>``
  or ``Authorization: Bearer <key>`` (401 otherwise).
- The body limit holds for chunked bodies too: bytes are counted as they arrive. Past the
  limit the rest of the body is read and thrown away (up to ``drain_bytes``) before the 413
  is sent, so ordinary clients (urllib, requests), which send the whole body before reading,
  see the answer instead of a broken pipe.
- Every answer gets ``X-Content-Type-Options: nosniff`` and ``Server-Timing: app;dur=<ms>``
  (the server's time from the request's arrival to the answer's start); uvicorn's ``server`` header is off
  (``hoitg serve``).
"""
from __future__ import annotations

import contextvars
import hmac
import json
import logging
import re
import time
import uuid

request_id: contextvars.ContextVar[str] = contextvars.ContextVar("hoitg_request_id", default="-")
_ID_OK = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
OPEN_PATHS = ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready")
log = logging.getLogger("hoitg.access")


class RequestIdFilter(logging.Filter):
    """Puts the current request's id on every log record (``%(request_id)s``)."""

    def filter(self, record):
        record.request_id = request_id.get()
        return True


class _TooLarge(Exception):
    pass


def _json_response(status: int, detail: str, headers: dict | None = None):
    body = json.dumps({"detail": detail}).encode()
    hs = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    hs += [(k.lower().encode(), str(v).encode()) for k, v in (headers or {}).items()]
    return {"type": "http.response.start", "status": status, "headers": hs}, {"type": "http.response.body",
                                                                            "body": body}


class Guard:
    def __init__(self, app, max_body_bytes: int, drain_bytes: int, api_key: str | None = None,
                 on_answer=None, limited_paths=("/v1/reconstruct", "/v2/")):
        self.app = app
        self.max_body = max_body_bytes
        self.drain = drain_bytes
        self.api_key = api_key or None
        self.on_answer = on_answer  # callback(path, status, seconds)
        self.limited = limited_paths

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        rid = headers.get("x-request-id", "")
        rid = rid if _ID_OK.match(rid) else uuid.uuid4().hex
        token = request_id.set(rid)
        scope["hoitg.request_id"] = rid  # for the 500 handler, which runs outside this layer
        path = scope.get("path", "")
        status = {"code": 500, "started": False}
        extra = [(b"x-request-id", rid.encode()), (b"x-content-type-options", b"nosniff")]

        received = {"n": 0, "done": False, "over": False}

        async def send_out(message):
            if received["over"]:  # the app's answer to a body cut short (400, 500): the 413 replaces it
                return
            if message["type"] == "http.response.start":
                status["code"], status["started"] = message["status"], True
                message = dict(message)
                took = f"app;dur={(time.perf_counter() - t0) * 1000:.1f}".encode()
                message["headers"] = list(message.get("headers", [])) + extra + [(b"server-timing", took)]
            await send(message)

        async def answer(code, detail, hdrs=None):
            start, body = _json_response(code, detail, hdrs)
            await send_out(start)
            await send(body)

        async def drain():
            while not received["done"] and received["n"] <= self.max_body + self.drain:
                m = await receive()
                if m["type"] != "http.request":
                    break
                received["n"] += len(m.get("body", b""))
                received["done"] = not m.get("more_body", False)

        limited = any(path.startswith(p) for p in self.limited)

        async def counted_receive():
            m = await receive()
            if m["type"] == "http.request":
                received["n"] += len(m.get("body", b""))
                received["done"] = not m.get("more_body", False)
                if limited and received["n"] > self.max_body and not status["started"]:
                    received["over"] = True
                    raise _TooLarge
            return m

        too_large = (f"the upload is larger than the limit of {self.max_body / 2**20:.1f} MB: send a smaller "
                     "image or masks (HOITG_MAX_UPLOAD_MB sets the limit)")
        try:
            if self.api_key and path not in OPEN_PATHS and not self._authorised(headers):
                await answer(401, "this server needs an API key: send it as 'X-API-Key: <key>' or "
                                  "'Authorization: Bearer <key>'", {"WWW-Authenticate": "Bearer"})
                return
            cl = headers.get("content-length", "")
            if limited and cl.isascii() and cl.isdigit() and int(cl) > self.max_body:
                await drain()
                await answer(413, too_large)
                return
            try:
                await self.app(scope, counted_receive, send_out)
            except Exception:
                if not received["over"]:
                    raise
            if received["over"]:
                received["over"] = False
                await drain()
                await answer(413, too_large)
        finally:
            dt = time.perf_counter() - t0
            if self.on_answer is not None:
                self.on_answer(path, status["code"], dt)
            log.info("%s %s -> %d in %.1f ms", scope.get("method", ""), path, status["code"], dt * 1000)
            request_id.reset(token)

    def _authorised(self, headers: dict) -> bool:
        given = headers.get("x-api-key")
        auth = headers.get("authorization", "")
        if given is None and auth.lower().startswith("bearer "):
            given = auth[7:].strip()
        return given is not None and hmac.compare_digest(given.encode(), self.api_key.encode())
