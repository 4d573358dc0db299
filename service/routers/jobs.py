"""Jobs: submit, list, get, events (SSE), cancel, delete, artifacts."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, StreamingResponse

from service.artifact_response import ArtifactResponse
from service.auth import Principal, Reader, Submitter
from service.deps import ExecutorDep, JsonBody, StorageDep, StoreDep
from service.errors import Problem, remove_or_503
from service.jobs_service import artifact_listing, job_public, submit_job
from service.pagination import PageSize, PageToken, check_page_size, invalid_page_token
from service.schemas import ArtifactList, ArtifactPublic, JobCreate, JobList, JobPublic
from service.settings import SettingsDep
from workers.jobs import JobState
from workers.store import FINAL_STATES, JobRow, PageTokenError, Store

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])
SSE_POLL_S = 0.2
SSE_MAX_POLL_S = 1.0
SSE_KEEPALIVE_S = 15.0


def _owned(store: Store, job_id: str, principal: Principal) -> JobRow:
    row = store.get_job(job_id)
    if row is None or row.parent_id or (not principal.is_admin and row.owner != principal.name):
        raise Problem(404, f"no job {job_id!r}")
    return row


@router.post("", status_code=202, response_model=JobPublic, dependencies=[JsonBody])
def create_job(
    body: JobCreate,
    principal: Submitter,
    settings: SettingsDep,
    store: StoreDep,
    storage: StorageDep,
    executor: ExecutorDep,
    idempotency_key: Annotated[str | None, Header(min_length=1, max_length=200)] = None,
) -> JSONResponse:
    row, created = submit_job(
        body,
        principal=principal,
        idempotency_key=idempotency_key,
        settings=settings,
        store=store,
        storage=storage,
        executor=executor,
    )
    public = job_public(store.get_job(row.id) or row, storage)
    headers = {"Location": f"/v1/jobs/{row.id}"}
    if not created:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(public.model_dump(mode="json"), status_code=202, headers=headers)


@router.get("", response_model=JobList)
def list_jobs(
    principal: Reader,
    settings: SettingsDep,
    store: StoreDep,
    storage: StorageDep,
    state: Annotated[list[JobState] | None, Query(max_length=6)] = None,
    page_size: PageSize = None,
    page_token: PageToken = None,
) -> JobList:
    """Newest first; ``state`` may be repeated (``?state=queued&state=running``): any of them."""
    size = check_page_size(settings, page_size)
    try:
        rows, token = store.list_jobs(
            state=tuple(sorted(set(state))) if state else None,
            owner=None if principal.is_admin else principal.name,
            page_size=size,
            page_token=page_token,
        )
    except PageTokenError as exc:
        raise invalid_page_token(exc) from exc
    return JobList(items=[job_public(r, storage) for r in rows], next_page_token=token)


@router.get("/{job_id}", response_model=JobPublic)
def get_job(job_id: str, principal: Reader, store: StoreDep, storage: StorageDep) -> JobPublic:
    return job_public(_owned(store, job_id, principal), storage)


@router.post("/{job_id}/cancel", status_code=202, response_model=JobPublic)
def cancel_job(
    job_id: str, principal: Submitter, store: StoreDep, storage: StorageDep
) -> JobPublic:
    """Cooperative: a queued job is cancelled at once; a running one stops at its next iteration."""
    _owned(store, job_id, principal)
    row = store.request_cancel(job_id)
    assert row is not None
    return job_public(store.get_job(job_id) or row, storage)


@router.delete("/{job_id}", status_code=204)
def delete_job(job_id: str, principal: Submitter, store: StoreDep, storage: StorageDep) -> Response:
    """Delete a job and its artifacts (an active job is cancelled first, then removed)."""
    row = _owned(store, job_id, principal)
    if row.state not in FINAL_STATES:
        store.request_cancel(job_id)
        row = store.get_job(job_id) or row
        if row.state not in FINAL_STATES:
            raise Problem(
                409,
                f"job {job_id} is {row.state}; it was asked to cancel, delete it once it has stopped",
            )
    remove_or_503(lambda: storage.remove_job(job_id, strict=True), job_id)
    store.delete_job(job_id)  # only once its files are gone: a record is never orphaned
    return Response(status_code=204)


@router.get(
    "/{job_id}/events",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}},
)
async def job_events(
    job_id: str,
    request: Request,
    principal: Reader,
    store: StoreDep,
    last_event_id: Annotated[str | None, Header(max_length=32)] = None,
) -> StreamingResponse:
    """Server-Sent Events: ``state`` and throttled ``progress`` events; resumable with Last-Event-ID."""
    await run_in_threadpool(_owned, store, job_id, principal)
    try:
        after = int(last_event_id) if last_event_id else 0
    except ValueError:
        raise Problem(400, "Last-Event-ID must be an integer event id") from None
    if not 0 <= after < 2**63:  # the store's ids are 64-bit integers
        raise Problem(400, "Last-Event-ID must be an event id between 0 and 2^63 - 1")

    async def stream() -> AsyncIterator[bytes]:
        last, idle, delay = after, 0.0, SSE_POLL_S
        yield b"retry: 1000\n\n"
        while True:
            events = await run_in_threadpool(store.events_after, job_id, last)
            for ev in events:
                last = ev.id
                yield f"id: {ev.id}\nevent: {ev.kind}\ndata: {json.dumps(ev.data)}\n\n".encode()
                if ev.kind == "state" and ev.data.get("state") in FINAL_STATES:
                    return
            if events:
                delay = SSE_POLL_S
                continue
            row = await run_in_threadpool(store.get_job, job_id)
            if row is None:  # deleted while queued: say so, rather than end without a word
                yield f"event: deleted\ndata: {json.dumps({'job_id': job_id})}\n\n".encode()
                return
            if row.state in FINAL_STATES and not await run_in_threadpool(
                store.events_after, job_id, last
            ):
                return
            if await request.is_disconnected():
                return
            idle += delay
            if idle >= SSE_KEEPALIVE_S:
                idle = 0.0
                yield b": keep-alive\n\n"
            await asyncio.sleep(delay)
            # a quiet job is polled less and less often (up to once a second), so a dashboard
            # with many tabs open does not load the database; any event resets the pace
            delay = min(SSE_MAX_POLL_S, delay * 1.5)

    return StreamingResponse(
        stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"}
    )


@router.get("/{job_id}/artifacts", response_model=ArtifactList)
def list_artifacts(
    job_id: str, principal: Reader, store: StoreDep, storage: StorageDep
) -> ArtifactList:
    row = _owned(store, job_id, principal)
    return ArtifactList(
        items=[
            ArtifactPublic(**a, href=f"/v1/jobs/{job_id}/artifacts/{a['name']}")
            for a in artifact_listing(row, storage)
        ]
    )


ARTIFACT_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"content": {"application/octet-stream": {}}},
    206: {"description": "partial content (Range)"},
}


def _artifact_route(method: str) -> Any:
    # GET and HEAD registered apart, each with its own operationId (one route with both methods
    # gave the OpenAPI schema the same id twice)
    return router.api_route(
        "/{job_id}/artifacts/{name}",
        methods=[method],
        response_class=ArtifactResponse,
        responses=ARTIFACT_RESPONSES,
        operation_id=f"{method.lower()}_artifact",
    )


@_artifact_route("HEAD")
@_artifact_route("GET")
def get_artifact(
    job_id: str, name: str, principal: Reader, store: StoreDep, storage: StorageDep
) -> ArtifactResponse:
    """One artifact (GET or HEAD); HTTP Range requests are answered with 206."""
    row = _owned(store, job_id, principal)
    path = storage.artifact_path(job_id, name) if row.state == "succeeded" else None
    if path is None:
        raise Problem(404, f"job {job_id} has no artifact {name!r}")
    from workers.storage import media_type

    return ArtifactResponse(path, media_type=media_type(name), filename=name)
