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
        ex = _Exchange(self, scope, headers, receive, send, rid, t0)
        try:
            await self._serve(scope, ex)
        finally:
            dt = time.perf_counter() - t0
            if self.on_answer is not None:
                self.on_answer(ex.path, ex.code, dt)
            log.info("%s %s -> %d in %.1f ms", scope.get("method", ""), ex.path, ex.code, dt * 1000)
            request_id.reset(token)

    async def _serve(self, scope, ex: "_Exchange") -> None:
        """The checks before the body is read (API key, declared size, a busy server), the app with its body
        counted, then the answer to a body refused mid-way (too large, stalled, cut short) or a client gone."""
        if self.api_key and not is_open(ex.path) and not self._authorised(ex.headers):
            await ex.answer(401, "this server needs an API key: send it as 'X-API-Key: <key>' or "
                                 "'Authorization: Bearer <key>'", {"WWW-Authenticate": "Bearer"})
            return
        cl = ex.headers.get("content-length", "")
        if ex.limited and cl.isascii() and cl.isdigit() and int(cl) > self.max_body:  # declared too large
            await ex.answer_unread(413, ex.too_large)
            return
        why_busy = self.busy() if (self.busy is not None and ex.limited and scope.get("method") == "POST") else None
        if why_busy:  # before the body is parsed: a busy server spends nothing on the upload
            await ex.answer_unread(503, why_busy, {"Retry-After": "1"})
            return
        try:
            await self.app(scope, ex.counted_receive, ex.send_out)
        except Exception:  # the app's own handling may also have turned ours into a 400 (suppressed)
            if not ex.over:
                raise
        if ex.why == "gone":
            ex.code = 499  # nginx's code for it: counted apart, not as the client's error
            if self.on_disconnect is not None:
                self.on_disconnect(ex.path)
        elif ex.why is not None:
            ex.over = False
            await ex.answer(ex.why[0], ex.why[1], {"Connection": "close"})
        elif ex.over:
            ex.over = False
            await ex.drain()
            await ex.answer(413, ex.too_large)

    def _authorised(self, headers: dict) -> bool:
        given = headers.get("x-api-key")
        auth = headers.get("authorization", "")
        if given is None and auth.lower().startswith("bearer "):
            given = auth[7:].strip()
        return given is not None and hmac.compare_digest(given.encode(), self.api_key.encode())


class _Exchange:
    """One HTTP request through the Guard: how much of its body came, whether it was refused (``over``, with
    ``why``), the answer's status, and the ways of answering it."""

    def __init__(self, guard: Guard, scope, headers: dict, receive, send, rid: str, t0: float):
        self.guard, self.headers, self.receive, self.send, self.t0 = guard, headers, receive, send, t0
        self.path = scope.get("path", "")
        self.code, self.started = 500, False
        self.extra = [(b"x-request-id", rid.encode()), (b"x-content-type-options", b"nosniff")]
        self.n, self.done, self.over, self.why = 0, False, False, None
        self.limited = any(self.path.startswith(p) for p in guard.limited)
        self.boundary = multipart_boundary(headers.get("content-type", "")) if self.limited else None
        self.tail = b""
        self.too_large = (f"the upload is larger than the limit of {guard.max_body / 2**20:.1f} MB: send a smaller "
                          "image or masks (HOITG_MAX_UPLOAD_MB sets the limit)")

    async def send_out(self, message):
        if self.over:  # the app's answer to a body cut short (400, 500): the 413 replaces it
            return
        if message["type"] == "http.response.start":
            self.code, self.started = message["status"], True
            message = dict(message)
            took = f"app;dur={(time.perf_counter() - self.t0) * 1000:.1f}".encode()
            message["headers"] = list(message.get("headers", [])) + self.extra + [(b"server-timing", took)]
        await self.send(message)

    async def answer(self, code, detail, hdrs=None):
        start, body = _json_response(code, detail, hdrs, self.path)
        await self.send_out(start)
        await self.send(body)

    async def answer_unread(self, code, detail, hdrs=None):
        """Answered without reading the body: a client that waits for "100 Continue" gets none (the body
        is never asked for); others have what they sent read for at most a second without data, so they
        see the answer instead of a broken pipe."""
        if self.headers.get("expect", "").lower() != "100-continue":
            await self.drain()
        await self.answer(code, detail, {**(hdrs or {}), "Connection": "close"})

    async def drain(self):
        """Read and drop the rest of the body (so that a client that sends it all before reading sees the
        answer), up to ``drain_bytes``, and only while it keeps coming (a second without data ends it)."""
        while not self.done and self.n <= self.guard.max_body + self.guard.drain:
            try:
                m = await asyncio.wait_for(self.receive(), 1.0)
            except asyncio.TimeoutError:
                break
            if m["type"] != "http.request":
                break
            self.n += len(m.get("body", b""))
            self.done = not m.get("more_body", False)

    def refuse(self, status_code: int, detail: str):
        self.over, self.why = True, (status_code, detail)
        return _Refused(detail)

    async def counted_receive(self):
        if self.done:  # the body is in: what follows is the wait for a disconnect, with no limit
            return await self.receive()
        try:
            m = await asyncio.wait_for(self.receive(), self.guard.body_timeout)
        except asyncio.TimeoutError:
            raise self.refuse(408, f"the upload stalled: no data for {self.guard.body_timeout:g} s; send it again "
                                   "(HOITG_BODY_TIMEOUT_S sets the limit)") from None
        if m["type"] == "http.disconnect" and not self.done:
            self.over, self.why = True, "gone"
            raise ClientGone
        if m["type"] == "http.request":
            chunk = m.get("body", b"")
            self.n += len(chunk)
            self.done = not m.get("more_body", False)
            if self.limited and self.n > self.guard.max_body and not self.started:
                self.over = True
                raise _TooLarge
            if self.boundary is not None:
                self.tail = (self.tail + chunk)[-(len(self.boundary) + 4096):]
                # a multipart body ends with its closing delimiter (an epilogue may follow): without it the
                # upload was cut short, and a part read from it would be a truncated file
                if self.done and b"--" + self.boundary + b"--" not in self.tail:
                    raise self.refuse(400, "the multipart body ends before its closing boundary (--"
                                      + self.boundary.decode("latin-1")[:70] + "--): the upload was cut short; "
                                      "send it again")
        return m
