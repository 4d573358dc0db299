"""Job submission: validate against the catalogue and the limits, record, split into slabs, enqueue."""

from __future__ import annotations

import logging
from typing import Any

from pydantic import ValidationError
from sqlalchemy.exc import IntegrityError

from service.auth import Principal
from service.errors import Problem, validation_errors
from service.schemas import ArtifactLink, JobCreate, JobPublic, Progress
from workers.executors import Executor
from workers.registry import find
from workers.settings import Settings
from workers.slabs import split_rows
from workers.storage import Storage
from workers.store import ActiveLimit, DatasetGone, JobRow, Store, as_utc, new_id
from workers.tasks import SERVER_PATH_PARAMS

log = logging.getLogger(__name__)


def job_public(row: JobRow, storage: Storage) -> JobPublic:
    links = []
    if row.state == "succeeded":
        for art in artifact_listing(row, storage):
            links.append(
                ArtifactLink(name=art["name"], href=f"/v1/jobs/{row.id}/artifacts/{art['name']}")
            )
    return JobPublic(
        id=row.id,
        state=row.state,  # type: ignore[arg-type]
        progress=Progress.model_validate(row.progress or {}),
        created=as_utc(row.created) or row.created,
        started=as_utc(row.started),
        finished=as_utc(row.finished),
        algorithm=row.algorithm,
        algorithm_version=row.algorithm_version,
        params=row.params,
        dataset_id=row.dataset_id,
        queue=row.queue,
        attempts=row.attempts,
        runs=row.runs or 0,
        artifacts=links,
        error=row.error,
        summary=row.summary,
        slabs=row.slabs_total,
        expires=as_utc(row.expires),
    )


def artifact_listing(row: JobRow, storage: Storage) -> list[dict[str, Any]]:
    """The worker's listing (no filesystem access per GET), else a fresh one."""
    if row.state != "succeeded":
        return []
    return row.artifacts if row.artifacts is not None else storage.artifacts(row.id)


def _angle_count(shape: dict[str, Any]) -> int | None:
    """Projections in a stored dataset (its shape is (angles, …), bins first when spectral)."""
    dims = list(shape.get("shape") or [])
    if shape.get("kind") == "spectral":
        dims = dims[1:]
    return int(dims[0]) if dims else None


def _iteration_limits(params: dict[str, Any], limit: int) -> None:
    for key, value in params.items():
        if "iterations" in key and isinstance(value, int) and value > limit:
            raise Problem(
                422,
                f"params.{key}: {value} exceeds the limit of {limit} iterations",
                errors=[{"field": f"params.{key}", "message": f"at most {limit}"}],
            )


def submit_job(
    body: JobCreate,
    *,
    principal: Principal,
    idempotency_key: str | None,
    settings: Settings,
    store: Store,
    storage: Storage,
    executor: Executor,
) -> tuple[JobRow, bool]:
    """Create and enqueue a job; returns (job, created) where created is False for a replay."""
    entry = find(body.algorithm, settings.diagnostics or None)
    if entry is None:
        raise Problem(
            422,
            f"unknown algorithm {body.algorithm!r}",
            errors=[{"field": "algorithm", "message": "unknown algorithm"}],
        )
    try:
        params = entry.params.model_validate(body.params)
    except ValidationError as exc:
        errors = validation_errors(list(exc.errors()), prefix="params.")
        raise Problem(
            422, "; ".join(f"{e['field']}: {e['message']}" for e in errors[:5]), errors=errors
        ) from exc
    # Stored and echoed under the public names (``lambda``, not the field ``lam``), as in the
    # catalogue's schema; the worker re-validates them by alias.
    params_json = params.model_dump(mode="json", by_alias=True)
    if idempotency_key:
        existing = store.find_idempotent(principal.name, idempotency_key)
        if existing is not None:
            return _replay(existing, body, entry.name, params_json, idempotency_key), False
    _iteration_limits(params_json, settings.max_iterations)
    _check_references(params_json, principal, store, storage)
    _check_server_paths(params_json, settings)
    dataset = store.get_dataset(body.dataset_id)
    if dataset is None or (not principal.is_admin and dataset.owner != principal.name):
        raise Problem(
            422,
            f"no dataset {body.dataset_id!r}",
            errors=[{"field": "dataset_id", "message": "not found"}],
        )
    if body.geometry is not None:
        from service.datasets_service import parse_geometry_field

        parse_geometry_field(body.geometry)  # a broken override is named before it is compared
    effective = body.geometry if isinstance(body.geometry, dict) else (dataset.geometry or {})
    mismatch = entry.mismatch(
        str(dataset.shape.get("kind", "projections")), str(effective.get("type", "")), effective
    )
    if mismatch is not None:
        field, message = mismatch
        raise Problem(
            422,
            f"{message} (dataset {dataset.id})",
            errors=[
                {
                    "field": "geometry"
                    if field == "geometry" and body.geometry is not None
                    else "dataset_id",
                    "message": message,
                }
            ],
        )
    geometry = body.geometry
    if geometry is not None:
        from pathlib import Path

        from service.datasets_service import parse_geometry_field
        from service.inspection import InvalidDataset, check_geometry, check_volume_size

        parse_geometry_field(geometry)
        try:
            check_volume_size(geometry, settings.max_array_elements)
            check_geometry(Path(dataset.path), geometry, dataset.format, dataset.shape["shape"])
        except InvalidDataset as exc:
            raise Problem(
                422, str(exc), errors=[{"field": "geometry", "message": str(exc)}]
            ) from exc
    angles = _angle_count(dataset.shape)
    # a default filled in at run time (a siren preset, spectral's Table 1 by view count)
    planning = getattr(params, "iterations_to_run", None)
    planned = planning(angles) if planning is not None else None
    if params_json.get("iterations") is None and planned and planned > settings.max_iterations:
        raise Problem(
            422,
            f"params.iterations: the default runs {planned} iterations, over the limit of "
            f"{settings.max_iterations}; set iterations",
            errors=[{"field": "params.iterations", "message": "default over the limit"}],
        )
    subsets = params_json.get("subsets")
    if isinstance(subsets, int) and angles is not None and subsets > angles:
        raise Problem(
            422,
            f"params.subsets: {subsets} exceeds the dataset's {angles} angles",
            errors=[{"field": "params.subsets", "message": f"at most {angles}"}],
        )
    if body.webhook_url is not None:
        from workers.webhooks import forbidden_target

        refused = forbidden_target(str(body.webhook_url))
        if refused:
            raise Problem(
                422,
                f"webhook_url: {refused}",
                errors=[{"field": "webhook_url", "message": refused}],
            )
    if body.webhook_url is not None and not settings.webhook_secret:
        raise Problem(
            422,
            "webhooks need TOMOSEG_WEBHOOK_SECRET on the server",
            errors=[{"field": "webhook_url", "message": "not configured"}],
        )
    wants_gpu = params_json.get("device") == "cuda" and entry.uses_device
    queue = body.queue or ("gpu" if wants_gpu else entry.queue)
    row = JobRow(
        id=new_id("job"),
        owner=principal.name,
        idempotency_key=idempotency_key,
        state="queued",
        algorithm=entry.name,
        algorithm_version=entry.version,
        params=params_json,
        dataset_id=dataset.id,
        geometry=geometry,
        queue=queue,
        progress={"fraction": 0.0, "stage": "queued"},
        webhook_url=str(body.webhook_url) if body.webhook_url else None,
    )
    slabs = _slab_plan(entry.slab_separable, geometry or dataset.geometry, settings.slab_rows)
    row.slabs_total = len(slabs)
    try:
        store.add_job(row, max_active=settings.max_active_jobs_per_key)
    except IntegrityError:  # a concurrent retry with the same Idempotency-Key won the race
        existing = store.find_idempotent(principal.name, idempotency_key or "")
        if existing is None:
            raise
        return _replay(existing, body, entry.name, params_json, idempotency_key or ""), False
    except ActiveLimit:
        raise Problem(
            429,
            f"at most {settings.max_active_jobs_per_key} active jobs per API key",
            headers={"Retry-After": "5"},
        ) from None
    except DatasetGone:
        raise Problem(
            422,
            f"dataset {dataset.id} was deleted while the job was being submitted",
            errors=[{"field": "dataset_id", "message": "deleted"}],
        ) from None
    children: list[JobRow] = []
    if slabs:
        for lo, hi in slabs:
            child = JobRow(
                id=new_id("slab"),
                owner=principal.name,
                state="queued",
                algorithm=entry.name,
                algorithm_version=entry.version,
                params=params_json,
                dataset_id=dataset.id,
                geometry=geometry,
                queue=queue,
                parent_id=row.id,
                rows_lo=lo,
                rows_hi=hi,
                progress={},
            )
            store.add_job(child)
            children.append(child)
    try:
        for job_id in [child.id for child in children] if slabs else [row.id]:
            executor.submit(job_id, queue)
    except Exception as exc:  # the broker is unreachable: take the job back, say so
        log.warning("could not publish job %s: %s", row.id, exc)
        store.delete_job(row.id)  # children too; a message already sent finds no job and exits
        raise Problem(
            503,
            "the job queue is unreachable; nothing was submitted, retry shortly",
            headers={"Retry-After": "5"},
        ) from exc
    return row, True


REFERENCE_PARAMS = {"calibration": "calibration.json"}
# parameters naming a file on the server (command line: any path; service: allowed roots only)


def _replay(
    existing: JobRow, body: JobCreate, algorithm: str, params: dict[str, Any], key: str
) -> JobRow:
    """The job an Idempotency-Key already made, if this request is the same one; else 422.

    Same means same algorithm, dataset, validated parameters (defaults filled in), geometry and
    queue, so a retry replays while a different request under a reused key is refused (as in
    the IETF Idempotency-Key draft) instead of silently answering with another job.
    """
    same = (
        existing.algorithm == algorithm
        and existing.dataset_id == body.dataset_id
        and existing.params == params
        and existing.geometry == body.geometry
        and (body.queue is None or existing.queue == body.queue)
    )
    if not same:
        raise Problem(
            422,
            f"Idempotency-Key {key!r} was already used for a different request (job "
            f"{existing.id}); use a new key for a new job",
            errors=[{"field": "Idempotency-Key", "message": "reused with a different request"}],
        )
    return existing


def _reference_problem(key: str, message: str) -> Problem:
    return Problem(
        422, f"params.{key}: {message}", errors=[{"field": f"params.{key}", "message": message}]
    )


def _check_references(
    params: dict[str, Any], principal: Principal, store: Store, storage: Storage
) -> None:
    """A reference parameter (e.g. ``calibration``) names a succeeded job of the same owner.

    The id scheme: the id of the job that wrote the artifact (``job_...``), or
    ``job_.../<artifact name>``; workers resolve it to the file with ``ctx.resolve_reference``.
    The artifact must exist now, so a wrong reference fails at submission, not in the worker.
    """
    for key, default_artifact in REFERENCE_PARAMS.items():
        value = params.get(key)
        if not isinstance(value, str) or not value:
            continue
        job_id, _, name = value.partition("/")
        if not job_id.startswith("job_"):
            raise _reference_problem(
                key, f"the service takes a job id (job_...) here, not {value[:80]!r}"
            )
        row = store.get_job(job_id)
        if row is None or (not principal.is_admin and row.owner != principal.name):
            raise _reference_problem(key, f"no job {job_id!r}")
        if row.state != "succeeded":
            raise _reference_problem(key, f"job {job_id} is {row.state}, not succeeded")
        artifact = name or default_artifact
        if artifact != default_artifact:  # e.g. job_x/volume.h5: failed only in the worker
            raise _reference_problem(
                key, f"{key} names a {default_artifact} artifact, not {artifact!r}"
            )
        if storage.artifact_path(job_id, artifact) is None:
            raise _reference_problem(key, f"job {job_id} has no artifact {artifact!r}")


def _check_server_paths(params: dict[str, Any], settings: Settings) -> None:
    """Parameters naming server files obey the registration rule: only under allowed roots,
    answered before any existence check, so that jobs cannot read or probe other files."""
    from service.datasets_service import resolve_registration

    for key in SERVER_PATH_PARAMS:
        value = params.get(key)
        if not isinstance(value, str) or not value:
            continue
        try:
            resolve_registration(value, settings.allowed_roots, settings.data_dir)
        except Problem as exc:
            detail = exc.detail
            if exc.status == 403 and not settings.allowed_roots:
                detail = (
                    "reading server files is disabled (set TOMOSEG_ALLOWED_ROOTS); "
                    "give materials and rules inline"
                )
            raise _reference_problem(key, detail) from None


def _slab_plan(
    separable: bool, geometry: dict[str, Any] | None, slab_rows: int
) -> list[tuple[int, int]]:
    if not separable or slab_rows <= 0 or not geometry or geometry.get("type") != "parallel3d":
        return []
    from algorithms.geometry import Parallel3D
    from algorithms.geometry_schema import geometry_from_json

    parsed = geometry_from_json(geometry, center_offset=0.0)  # the centre does not matter here
    # Rows that interpolate between volume slices do not split into independent slabs.
    if not isinstance(parsed, Parallel3D) or not parsed.one_slice_per_row:
        return []
    if parsed.det_rows <= slab_rows:
        return []
    return split_rows(parsed.det_rows, slab_rows)
