"""Shared query parameters and errors of the keyset-paginated listings."""

from __future__ import annotations

from typing import Annotated

from fastapi import Query

from service.errors import Problem
from service.settings import Settings

PageSize = Annotated[int | None, Query(ge=1, le=1000)]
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
