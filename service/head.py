"""ASGI middleware answering HEAD on the JSON resources as GET without the body (RFC 9110 §9.3.2)."""

from __future__ import annotations

from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send


class HeadAsGet:
    """FastAPI routes declared with GET do not take HEAD (405); HTTP says every GET resource
    should. The request runs as GET and only the headers go out. Artifacts have their own HEAD
    route; the event stream is left alone (a HEAD must not hold a stream open)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = str(scope.get("path", ""))
        if (
            scope["type"] != "http"
            or scope.get("method") != "HEAD"
            or "/artifacts/" in path
            or path.endswith("/events")
            or path.startswith("/v1/uploads")  # tus defines its own HEAD
        ):
            await self.app(scope, receive, send)
            return

        async def headers_only(message: Message) -> None:
            if message["type"] == "http.response.body":
                if not message.get("more_body", False):
                    await send({"type": "http.response.body", "body": b""})
                return
            await send(message)

        await self.app({**scope, "method": "GET"}, receive, headers_only)


def install(app: Any) -> None:
    """Add the middleware to a Starlette/FastAPI app."""
    app.add_middleware(HeadAsGet)
