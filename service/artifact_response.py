"""Artifact downloads: starlette's FileResponse with RFC 9110 Range handling and problem+json errors."""

from __future__ import annotations

import os

from fastapi.responses import FileResponse
from starlette.datastructures import Headers
from starlette.responses import MalformedRangeHeader, RangeNotSatisfiable, Response
from starlette.types import Receive, Scope, Send

from service.errors import problem_response


class ArtifactResponse(FileResponse):
    """A file download; GET and HEAD, ``Range`` answered with 206.

    RFC 9110 §14.2: a Range header the server cannot parse is ignored (200, the whole file), not
    an error; an unsatisfiable one is 416 with ``Content-Range: bytes */size``, sent here as
    problem+json like every other error of the API.
    """

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if_none_match = Headers(scope=scope).get("if-none-match")
        if if_none_match is not None and self._matches(if_none_match):
            # RFC 9110 §13.1.2: the copy the client holds is current; no body
            not_modified = Response(status_code=304, headers={"etag": self.headers["etag"]})
            await not_modified(scope, receive, send)
            return
        http_range = Headers(scope=scope).get("range")
        if http_range is not None:
            size = os.stat(self.path).st_size
            try:
                self._parse_range_header(http_range, size)
            except MalformedRangeHeader:
                headers = [(k, v) for k, v in scope["headers"] if k.lower() != b"range"]
                scope = {**scope, "headers": headers}
            except RangeNotSatisfiable:
                kept = satisfiable_ranges(http_range, size)
                if kept:  # RFC 9110 §14.2: 416 only when no range can be served
                    headers = [(k, v) for k, v in scope["headers"] if k.lower() != b"range"]
                    scope = {**scope, "headers": [*headers, (b"range", kept.encode())]}
                    await super().__call__(scope, receive, send)
                    return
                response = problem_response(
                    416,
                    f"the requested range lies outside the file's {size} bytes",
                    headers={"Content-Range": f"bytes */{size}"},
                    instance=scope.get("path", ""),
                )
                await response(scope, receive, send)
                return
        await super().__call__(scope, receive, send)

    def _matches(self, if_none_match: str) -> bool:
        """Whether If-None-Match names this file's current ETag (weak comparison, or ``*``)."""
        self.set_stat_headers(os.stat(self.path))
        etag = self.headers.get("etag", "")
        tags = [t.strip().removeprefix("W/") for t in if_none_match.split(",")]
        return bool(etag) and (if_none_match.strip() == "*" or etag.removeprefix("W/") in tags)


def satisfiable_ranges(header: str, size: int) -> str:
    """The ranges of a ``bytes=`` header that a file of ``size`` bytes can serve, as a header
    value ("" when none): a range starting at or past the end, or an empty suffix, is dropped."""
    unit, _, spec = header.partition("=")
    if unit.strip().lower() != "bytes":
        return ""
    kept = []
    for part in spec.split(","):
        first, dash, last = part.strip().partition("-")
        if not dash:
            continue
        first, last = first.strip(), last.strip()
        if first.isdigit() and int(first) < size:
            kept.append(f"{first}-{last}")
        elif not first and last.isdigit() and int(last) > 0 and size > 0:
            kept.append(f"-{last}")
    return f"bytes={','.join(kept)}" if kept else ""
