"""Shared query parameters and errors of the keyset-paginated listings."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import FastAPI, Query

from service.errors import Problem
from service.settings import Settings

PageSize = Annotated[int | None, Query(ge=1)]  # the maximum is the deployment's (below)
PageToken = Annotated[str | None, Query(max_length=500)]


DEFAULT_PAGE_SIZE = 50


def check_page_size(settings: Settings, page_size: int | None) -> int:
    """The page size to use: the one asked for, refused (422 naming the field) when larger than
    the deployment allows; when none is asked for, 50 or the deployment's maximum if smaller."""
    if page_size is None:
        return min(DEFAULT_PAGE_SIZE, settings.max_page_size)
    if page_size > settings.max_page_size:
        raise Problem(
            422,
            f"page_size: at most {settings.max_page_size}",
            errors=[{"field": "page_size", "message": "too large"}],
        )
    return page_size


def invalid_page_token(exc: Exception) -> Problem:
    """The 400 answer for a page token that does not decode."""
    return Problem(400, str(exc), errors=[{"field": "page_token", "message": "invalid"}])


def document_page_size(app: FastAPI, maximum: int) -> None:
    """Make the OpenAPI schema state this deployment's ``max_page_size`` on every listing."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = build()
            for operations in schema.get("paths", {}).values():
                for operation in operations.values():
                    for parameter in operation.get("parameters", []):
                        if parameter.get("name") == "page_size":
                            for option in parameter["schema"].get("anyOf", [parameter["schema"]]):
                                if option.get("type") == "integer":
                                    option["maximum"] = maximum
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
