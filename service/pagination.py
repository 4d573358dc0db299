"""Shared query parameters and errors of the keyset-paginated listings."""

from __future__ import annotations

from typing import Annotated

from fastapi import Query

from service.errors import Problem
from service.settings import Settings

PageSize = Annotated[int, Query(ge=1, le=1000)]
PageToken = Annotated[str | None, Query(max_length=500)]


def check_page_size(settings: Settings, page_size: int) -> None:
    """Refuse a page larger than the deployment allows (422 naming the field)."""
    if page_size > settings.max_page_size:
        raise Problem(
            422,
            f"page_size: at most {settings.max_page_size}",
            errors=[{"field": "page_size", "message": "too large"}],
        )


def invalid_page_token(exc: Exception) -> Problem:
    """The 400 answer for a page token that does not decode."""
    return Problem(400, str(exc), errors=[{"field": "page_token", "message": "invalid"}])
