"""RFC 9457 problem+json: one exception type for the service and handlers for everything else."""

from __future__ import annotations

import errno
import logging
from collections.abc import Callable, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

PROBLEM = "application/problem+json"
TUS_PREFIX, TUS_RESUMABLE = "/v1/uploads", "1.0.0"
log = logging.getLogger(__name__)

TITLES = {
    400: "Bad Request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not Found",
    405: "Method Not Allowed",
    408: "Request Timeout",
    409: "Conflict",
    412: "Precondition Failed",
    413: "Content Too Large",
    415: "Unsupported Media Type",
    416: "Range Not Satisfiable",
    422: "Unprocessable Content",
    423: "Locked",
    429: "Too Many Requests",
    500: "Internal Server Error",
    503: "Service Unavailable",
    507: "Insufficient Storage",
}


class Problem(Exception):
    """An error the API reports as problem+json (``extra`` adds members such as ``errors``)."""

    def __init__(self, status: int, detail: str, *, title: str | None = None, **extra: Any) -> None:
        super().__init__(detail)
        self.status, self.detail = status, detail
        self.title = title or TITLES.get(status, "Error")
        self.extra = extra
        self.headers: dict[str, str] = extra.pop("headers", None) or {}


def problem_response(
    status: int,
    detail: str,
    request: Request | None = None,
    *,
    title: str | None = None,
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": "about:blank",
        "title": title or TITLES.get(status, "Error"),
        "status": status,
        "detail": detail,
    }
    if request is not None:
        body["instance"] = request.url.path
        if request.url.path.startswith(TUS_PREFIX) and request.method != "OPTIONS":
            # tus 1.0: every response but OPTIONS carries Tus-Resumable, errors included
            headers = {"Tus-Resumable": TUS_RESUMABLE, **(headers or {})}
    body.update(extra)
    return JSONResponse(body, status_code=status, media_type=PROBLEM, headers=headers)


SOURCES = ("body", "query", "path", "header", "cookie")


def _loc(loc: tuple[Any, ...] | list[Any], prefix: str, request_source: bool) -> str:
    parts = [str(p) for p in loc]
    if request_source and parts and parts[0] in SOURCES:
        parts = parts[1:]  # FastAPI's leading "body"/"query"/...: not a field of the request
    field = prefix + ".".join(parts)
    return field.rstrip(".") or "body"  # a whole-object error: the object's own name


def validation_errors(
    errors: Sequence[Any], prefix: str = "", request_source: bool = False
) -> list[dict[str, str]]:
    """pydantic errors as ``{"field", "message"}`` (fields as dotted paths under ``prefix``)."""
    return [
        {
            "field": _loc(err.get("loc", ()), prefix, request_source),
            "message": str(err.get("msg", "")),
        }
        for err in errors
    ]


def install(app: FastAPI) -> None:
    """Register the handlers: nothing leaves the API as a bare 500 or a non-problem error."""

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        return problem_response(
            exc.status, exc.detail, request, title=exc.title, headers=exc.headers, **exc.extra
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        raw = list(exc.errors())
        if any(err.get("type") == "json_invalid" for err in raw):
            return problem_response(400, "the request body is not valid JSON", request)
        errors = validation_errors(raw, request_source=True)
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors[:5])
        # A malformed header (e.g. an over-long Idempotency-Key) is a bad request, not bad data.
        status = 400 if any(err.get("loc", ("",))[0] == "header" for err in raw) else 422
        return problem_response(status, detail, request, errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            headers["Allow"] = allowed_methods(app, request) or headers.get("Allow", "")
        return problem_response(exc.status_code, str(exc.detail), request, headers=headers)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        if storage_full(exc):
            log.error("storage full on %s: %s", request.url.path, exc)
            return problem_response(
                507,
                "the server's storage is full; nothing was stored, retry once space is freed",
                request,
                headers={"Connection": "close"},  # an unread request body may follow
            )
        log.exception("unhandled error on %s", request.url.path)
        return problem_response(500, "internal error; see the server log", request)


def storage_full(exc: BaseException) -> bool:
    """A full disk or quota, from the file system or from SQLite on the same disk."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    text = str(getattr(exc, "orig", exc)).lower()
    return "database or disk is full" in text


def allowed_methods(app: FastAPI, request: Request) -> str:
    """Every method of every route on this path: Starlette's 405 names the first route's only."""
    methods = {
        method
        for method in ("DELETE", "GET", "HEAD", "OPTIONS", "PATCH", "POST", "PUT")
        for route in app.router.routes
        if route.matches({**request.scope, "method": method})[0] == Match.FULL
    }
    if "GET" in methods and not request.url.path.endswith("/events"):
        methods.add("HEAD")  # service.head answers HEAD on GET resources
    return ", ".join(sorted(methods))


def remove_or_503(remove: Callable[[], None], what: str) -> None:
    """Run ``remove``; a storage failure is a 503 that keeps the record, so a retry can finish."""
    try:
        remove()
    except OSError as exc:
        raise Problem(
            503,
            f"could not delete the files of {what} ({exc.strerror or exc}); it is kept, retry "
            "once the storage is writable",
        ) from exc
