"""The outermost layer of the app (pure ASGI): request ids, the API key, the body limit,
security headers, and one count per answer.

- ``X-Request-ID``: taken from the request when it is a short token (letters, digits,
  ``-_.:``; at most 128 characters), else generated; on every answer and, through
  :data:`request_id`, on every log line the request causes.
- ``HOITG_API_KEY``: when set, every API path needs ``X-API-Key: <key>`` or ``Authorization: Bearer
  <key>`` (401 otherwise, with a message saying how to send it). Open without it: the health probes, the
  web page and its assets, the docs and the OpenAPI document (they hold no data; the page and the docs ask
  for the key for the API calls they make). CORS (``HOITG_CORS_ORIGINS``) sits outside this layer, so a
  browser's preflight is answered before any key is asked for and a 401 carries the CORS headers.
- The body limit holds for chunked bodies too: bytes are counted as they arrive. Past the
  limit the rest of the body is read and thrown away (up to ``drain_bytes``) before the 413
  is sent, so ordinary clients (urllib, requests), which send the whole body before reading,
  see the answer instead of a broken pipe.
- Every answer gets ``X-Content-Type-Options: nosniff`` and ``Server-Timing: app;dur=<ms>``
  (the server's time from the request's arrival to the answer's start); uvicorn's ``server`` header is off
  (``hoitg serve``).
"""
from __future__ import annotations

import asyncio
import contextvars
import hmac
import json
import logging
import re
import time
import uuid

request_id: contextvars.ContextVar[str] = contextvars.ContextVar("hoitg_request_id", default="-")
_ID_OK = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
OPEN_PATHS = ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready", "/", "/docs", "/openapi.json",
              "/favicon.ico")
OPEN_PREFIXES = ("/docs-assets/", "/static/")
log = logging.getLogger("hoitg.access")


def is_open(path: str) -> bool:
    """Whether ``path`` is served without the API key (the probes, the page, the docs)."""
    return path in OPEN_PATHS or path.startswith(OPEN_PREFIXES)


class RequestIdFilter(logging.Filter):
    """Puts the current request's id on every log record (``%(request_id)s``)."""

    def filter(self, record):
        record.request_id = request_id.get()
        return True


class _TooLarge(Exception):
    pass


class _Refused(Exception):
    """The body cannot be served (it stalled, or its multipart framing is cut short): answered here, with
    the status and message ``received["why"]`` holds (the app may have caught this on its way)."""


class ClientGone(Exception):
    """The client disconnected before its body was complete: nobody is left to answer."""


def multipart_boundary(content_type: str) -> bytes | None:
    """``multipart/form-data; boundary=X`` -> b"X" (None for other types)."""
    if not content_type.lower().startswith("multipart/form-data"):
        return None
    for part in content_type.split(";")[1:]:
        k, _, v = part.strip().partition("=")
        if k.strip().lower() == "boundary" and v:
            return v.strip().strip('"').encode("latin-1")
    return None


def error_key(path: str) -> str:
    """The error body's key: ``error`` on the Open Inference Protocol's /v2 paths (as v2 says), else
    ``detail`` (FastAPI's)."""
    return "error" if path == "/v2" or path.startswith("/v2/") else "detail"


def _json_response(status: int, detail: str, headers: dict | None = None, path: str = ""):
    body = json.dumps({error_key(path): detail}).encode()
    hs = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    hs += [(k.lower().encode(), str(v).encode()) for k, v in (headers or {}).items()]
    return {"type": "http.response.start", "status": status, "headers": hs}, {"type": "http.response.body",
                                                                            "body": body}


class Guard:
    def __init__(self, app, max_body_bytes: int, drain_bytes: int, api_key: str | None = None,
                 on_answer=None, limited_paths=("/v1/reconstruct", "/v2/"), body_timeout_s: float = 30.0,
                 on_disconnect=None, busy=None, on_start=None):
        self.app = app
        self.busy = busy  # () -> str | None: why the server cannot take another upload now (503 before reading it)
        self.body_timeout = body_timeout_s
        self.on_disconnect = on_disconnect  # callback(path): a client gone mid-upload
        self.max_body = max_body_bytes
        self.drain = drain_bytes
        self.api_key = api_key or None
        self.on_answer = on_answer  # callback(path, status, seconds)
        self.on_start = on_start  # callback(): a request starts (on_answer ends it)
        self.limited = limited_paths

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        rid = headers.get("x-request-id", "")
        rid = rid if _ID_OK.match(rid) else uuid.uuid4().hex
        token = request_id.set(rid)
        if self.on_start is not None:
            self.on_start()
        scope["hoitg.request_id"] = rid  # for the 500 handler, which runs outside this layer
        path = scope.get("path", "")
        status = {"code": 500, "started": False}
        extra = [(b"x-request-id", rid.encode()), (b"x-content-type-options", b"nosniff")]

        received = {"n": 0, "done": False, "over": False, "why": None}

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
            start, body = _json_response(code, detail, hdrs, path)
            await send_out(start)
            await send(body)

        async def drain():
            """Read and drop the rest of the body (so that a client that sends it all before reading sees the
            answer), up to ``drain_bytes``, and only while it keeps coming (a second without data ends it)."""
            while not received["done"] and received["n"] <= self.max_body + self.drain:
                try:
                    m = await asyncio.wait_for(receive(), 1.0)
                except asyncio.TimeoutError:
                    break
                if m["type"] != "http.request":
                    break
                received["n"] += len(m.get("body", b""))
                received["done"] = not m.get("more_body", False)

        limited = any(path.startswith(p) for p in self.limited)
        boundary = multipart_boundary(headers.get("content-type", "")) if limited else None
        tail = {"b": b""}

        def refuse(status_code: int, detail: str):
            received["over"], received["why"] = True, (status_code, detail)
            return _Refused(detail)

        async def counted_receive():
            if received["done"]:  # the body is in: what follows is the wait for a disconnect, with no limit
                return await receive()
            try:
                m = await asyncio.wait_for(receive(), self.body_timeout)
            except asyncio.TimeoutError:
                raise refuse(408, f"the upload stalled: no data for {self.body_timeout:g} s; send it again "
                                  "(HOITG_BODY_TIMEOUT_S sets the limit)") from None
            if m["type"] == "http.disconnect" and not received["done"]:
                received["over"], received["why"] = True, "gone"
                raise ClientGone
            if m["type"] == "http.request":
                chunk = m.get("body", b"")
                received["n"] += len(chunk)
                received["done"] = not m.get("more_body", False)
                if limited and received["n"] > self.max_body and not status["started"]:
                    received["over"] = True
                    raise _TooLarge
                if boundary is not None:
                    tail["b"] = (tail["b"] + chunk)[-(len(boundary) + 4096):]
                    # a multipart body ends with its closing delimiter (an epilogue may follow): without it the
                    # upload was cut short, and a part read from it would be a truncated file
                    if received["done"] and b"--" + boundary + b"--" not in tail["b"]:
                        raise refuse(400, "the multipart body ends before its closing boundary (--"
                                     + boundary.decode("latin-1")[:70] + "--): the upload was cut short; send it "
                                     "again")
            return m

        too_large = (f"the upload is larger than the limit of {self.max_body / 2**20:.1f} MB: send a smaller "
                     "image or masks (HOITG_MAX_UPLOAD_MB sets the limit)")
        try:
            if self.api_key and not is_open(path) and not self._authorised(headers):
                await answer(401, "this server needs an API key: send it as 'X-API-Key: <key>' or "
                                  "'Authorization: Bearer <key>'", {"WWW-Authenticate": "Bearer"})
                return
            cl = headers.get("content-length", "")
            async def answer_unread(code, detail, hdrs=None):
                """Answered without reading the body: a client that waits for "100 Continue" gets none (the body
                is never asked for); others have what they sent read for at most a second without data, so they
                see the answer instead of a broken pipe."""
                if headers.get("expect", "").lower() != "100-continue":
                    await drain()
                await answer(code, detail, {**(hdrs or {}), "Connection": "close"})

            if limited and cl.isascii() and cl.isdigit() and int(cl) > self.max_body:  # declared too large
                await answer_unread(413, too_large)
                return
            why_busy = self.busy() if (self.busy is not None and limited and scope.get("method") == "POST") else None
            if why_busy:  # before the body is parsed: a busy server spends nothing on the upload
                await answer_unread(503, why_busy, {"Retry-After": "1"})
                return
            try:
                await self.app(scope, counted_receive, send_out)
            except Exception:  # the app's own handling may also have turned ours into a 400 (suppressed)
                if not received["over"]:
                    raise
            why = received["why"]
            if why == "gone":
                status["code"] = 499  # nginx's code for it: counted apart, not as the client's error
                if self.on_disconnect is not None:
                    self.on_disconnect(path)
            elif why is not None:
                received["over"] = False
                await answer(why[0], why[1], {"Connection": "close"})
            elif received["over"]:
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
