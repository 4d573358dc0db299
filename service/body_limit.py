"""ASGI middleware bounding request bodies that are not streamed uploads (JSON and the rest)."""

from __future__ import annotations

import asyncio
import json
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

# Bodies the upload routes stream to disk under max_upload_bytes themselves: only these routes
# may take them (a JSON route given such a content type would still read it whole first).
STREAMED_TYPES = (
    "multipart/form-data",
    "application/octet-stream",
    "application/x-hdf5",
    "application/offset+octet-stream",
)
UPLOAD_ROUTES = (("POST", "/v1/datasets"), ("PATCH", "/v1/uploads/"))
TUS_PREFIX = "/v1/uploads"


def _content_type(scope: Scope) -> str:
    for name, value in scope.get("headers", []):
        if name == b"content-type":
            return value.decode("latin-1").split(";", 1)[0].strip().lower()
    return ""


def _header(scope: Scope, name: bytes) -> str:
    for key, value in scope.get("headers", []):
        if key == name:
            return value.decode("latin-1")
    return ""


def _declared_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", []):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


class BodyLimit:
    """Answers 413 for a non-upload body over ``limit`` bytes, declared or streamed (chunked).

    FastAPI reads a JSON body before it runs the route's dependencies (the API key check among
    them), so without this any client could make the server buffer an unbounded body.
    The body is read here, at most ``limit`` bytes, and replayed to the app.
    """

    def __init__(self, app: ASGIApp, limit: int, idle_timeout_s: float = 300.0) -> None:
        self.app, self.limit, self.idle_timeout_s = app, limit, idle_timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        coding = _header(scope, b"content-encoding").strip().lower()
        if scope["type"] == "http" and coding not in ("", "identity"):
            # RFC 9110 §8.4: a coding the server does not apply is 415, not a misread body
            await self._answer(
                scope,
                send,
                415,
                f"Content-Encoding {coding!r} is not supported: send the body as is",
            )
            return
        if scope["type"] != "http" or _is_upload(scope):
            await self.app(scope, receive, send)
            return
        declared = _declared_length(scope)
        if declared is not None and declared > self.limit:
            await self._answer(
                scope,
                send,
                413,
                f"request body larger than {self.limit} bytes "
                "(uploads: multipart, application/octet-stream or tus)",
            )
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            try:
                message = await asyncio.wait_for(receive(), timeout=self.idle_timeout_s)
            except TimeoutError:  # a client that stalls mid-body must not hold the connection
                await self._answer(
                    scope, send, 408, f"the request body sent nothing for {self.idle_timeout_s:g} s"
                )
                return
            if message["type"] != "http.request":  # a disconnect: let the app see it
                await self.app(scope, _replay(chunks, message, receive), send)
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.limit:
                await self._answer(
                    scope,
                    send,
                    413,
                    f"request body larger than {self.limit} "
                    "bytes (uploads: multipart, application/octet-stream or tus)",
                )
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        await self.app(scope, _replay(chunks, None, receive), send)

    async def _answer(self, scope: Scope, send: Send, status: int, detail: str) -> None:
        title = {413: "Content Too Large", 408: "Request Timeout", 415: "Unsupported Media Type"}[
            status
        ]
        body = json.dumps(
            {
                "type": "about:blank",
                "title": title,
                "status": status,
                "detail": detail,
                "instance": scope.get("path", ""),
            }
        ).encode()
        headers = [
            (b"content-type", b"application/problem+json"),
            (b"content-length", str(len(body)).encode()),
            (b"connection", b"close"),
        ]
        if str(scope.get("path", "")).startswith(TUS_PREFIX):
            headers.append((b"tus-resumable", b"1.0.0"))  # on every tus answer, errors too
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})


def _is_upload(scope: Scope) -> bool:
    """A streamed upload body on a route that streams it to disk itself."""
    if _content_type(scope) not in STREAMED_TYPES:
        return False
    method, path = scope.get("method", ""), str(scope.get("path", "")).rstrip("/")
    return any(
        method == m and (path == p.rstrip("/") or (p.endswith("/") and path.startswith(p)))
        for m, p in UPLOAD_ROUTES
    )


def _replay(chunks: list[bytes], last: Message | None, receive: Receive) -> Receive:
    """A ``receive`` that hands the buffered body over in one message, then defers to the socket."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            if last is not None and not chunks:
                return last
            return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
        return await receive()

    return replay


def install(app: Any, limit: int, idle_timeout_s: float = 300.0) -> None:
    """Add the middleware to a Starlette/FastAPI app."""
    app.add_middleware(BodyLimit, limit=limit, idle_timeout_s=idle_timeout_s)
