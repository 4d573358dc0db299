"""Shared dependencies: the store, the storage and the executor of the running app."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from workers.executors import Executor
from workers.storage import Storage
from workers.store import Store


async def get_store(request: Request) -> Store:
    return request.app.state.store


async def get_storage(request: Request) -> Storage:
    return request.app.state.storage


async def get_executor(request: Request) -> Executor:
    return request.app.state.executor


StoreDep = Annotated[Store, Depends(get_store)]
StorageDep = Annotated[Storage, Depends(get_storage)]
ExecutorDep = Annotated[Executor, Depends(get_executor)]


async def require_json(request: Request) -> None:
    """415 for a body that is not JSON (FastAPI would answer 422 "valid dictionary").

    Dependencies run before FastAPI reports body validation errors, so this answers first.
    """
    from service.errors import Problem

    media = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if media != "application/json" and not media.endswith("+json"):
        raise Problem(415, f"unsupported content type {media or 'none'!r}: send application/json")


JsonBody = Depends(require_json)
