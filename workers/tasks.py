"""The thin job task: claim by id -> run the pipeline with a progress/cancel callback -> record the outcome.

The same function runs under Celery and under the local process pool.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import threading
import time
from pathlib import Path
from typing import Any

from workers.jobs import JobOutcome, error_record
from workers.registry import find
from workers.settings import Settings
from workers.storage import Storage, file_identity
from workers.store import FINAL_STATES, DatasetRow, JobRow, Store

log = logging.getLogger(__name__)


class TimeLimitExceeded(Exception):
    """The job ran past the soft time limit."""


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{threading.get_ident()}"


class _Heartbeat(threading.Thread):
    """Renews the lease while the pipeline runs, so a reaper only takes over when the worker died."""

    def __init__(self, store: Store, job_id: str, worker: str, lease_s: float) -> None:
        super().__init__(daemon=True, name=f"lease-{job_id}")
        self.store, self.job_id, self.worker, self.lease_s = store, job_id, worker, lease_s
        self.stopped = threading.Event()
        self.lost = False

    def run(self) -> None:
        while not self.stopped.wait(self.lease_s / 3):
            try:
                if not self.store.renew(self.job_id, self.worker, self.lease_s):
                    self.lost = True
                    return
            except Exception:  # a database blip must not kill the job; the next beat retries
                log.warning("lease renewal failed for %s", self.job_id, exc_info=True)


class _Progress:
    """The ProgressFn of a job: throttled events, cancel flag, soft time limit."""

    def __init__(
        self, store: Store, job_id: str, settings: Settings, heartbeat: _Heartbeat
    ) -> None:
        self.store, self.job_id, self.settings, self.heartbeat = store, job_id, settings, heartbeat
        self.started = time.monotonic()
        self.last_emit = 0.0
        self.last_stage = ""
        self.last: dict[str, Any] = {}

    def __call__(
        self,
        *,
        stage: str,
        fraction: float,
        iteration: int | None = None,
        iterations: int | None = None,
        message: str = "",
    ) -> None:
        from workers.pipelines.context import JobCancelled

        now = time.monotonic()
        self.last = {
            "fraction": max(0.0, min(1.0, float(fraction))),
            "stage": stage,
            "iteration": iteration,
            "iterations": iterations,
            "message": message,
        }
        # Events are throttled (SSE clients need a few per second, not one per iteration).
        emit = (
            stage != self.last_stage
            or now - self.last_emit >= self.settings.progress_interval_s
            or fraction >= 1.0
        )
        if emit:
            self.last_emit, self.last_stage = now, stage
        cancelled = self.store.record_progress(self.job_id, self.last, emit=emit)
        if cancelled or self.heartbeat.lost:
            raise JobCancelled("cancel requested" if cancelled else "lease lost")
        if now - self.started > self.settings.soft_time_limit_s:
            raise TimeLimitExceeded(
                f"ran past the soft time limit of {self.settings.soft_time_limit_s} s"
            )


def _resolver(store: Store, storage: Storage):  # noqa: ANN202 - returns Callable[[str], Path]
    """Reference ids: a calibration (or any) job id -> that job's artifact (calibration.json)."""

    def resolve(reference: str) -> Path:
        name = "calibration.json"
        job_id = reference
        if "/" in reference:  # "<job id>/<artifact name>"
            job_id, name = reference.split("/", 1)
        row = store.get_job(job_id)
        if row is None or row.state != "succeeded":
            raise ValueError(f"reference {reference!r} is not a succeeded job")
        path = storage.artifact_path(job_id, name)
        if path is None:
            raise ValueError(f"job {job_id} has no artifact {name!r}")
        return path

    return resolve


SERVER_PATH_PARAMS = ("library",)  # parameters naming a file on the server


def _check_server_paths(params: dict[str, Any], settings: Settings) -> None:
    """Checked at submission and again here: the file may have been replaced by a link since."""
    roots = [Path(root).resolve() for root in settings.allowed_roots]
    for key in SERVER_PATH_PARAMS:
        value = params.get(key)
        if not isinstance(value, str) or not value:
            continue
        try:
            real = Path(value).resolve(strict=True)
        except (OSError, RuntimeError):
            raise ValueError(f"params.{key}: {value} does not exist any more") from None
        inside_data = real.is_relative_to(Path(settings.data_dir).resolve())
        if (
            not any(real.is_relative_to(root) for root in roots)
            or not real.is_file()
            or inside_data
        ):
            raise ValueError(
                f"params.{key}: {value} now leads outside the allowed roots or to no regular file"
            )


def _check_dataset_file(dataset: DatasetRow, settings: Settings) -> None:
    """The file is still the one validated: same size, and (HDF5) no reference to files outside
    what it may read. A registered file stays under its owner's control after registration."""
    path = Path(dataset.path)
    how = "registered" if dataset.registered else "uploaded"
    try:
        size = path.stat().st_size
        real = path.resolve(strict=True)
    except (OSError, RuntimeError):
        raise ValueError(f"the dataset file {path.name} does not exist any more") from None
    if size != dataset.size:
        raise ValueError(
            f"the dataset file {path.name} changed since it was {how} ({dataset.size} bytes "
            f"then, {size} now); register or upload it again"
        )
    if dataset.registered and real != path:  # registrations store the real path
        raise ValueError(
            f"the dataset file {path.name} was replaced by a link (to {real.name}) since it was "
            f"{how}; register the file it should be again"
        )
    recorded = dataset.shape.get("file")  # registrations only: uploads are the service's own
    if dataset.registered and isinstance(recorded, dict) and recorded != file_identity(path):
        raise ValueError(
            f"the dataset file {path.name} was rewritten since it was {how} (its inode or "
            "modification time changed); register or upload it again"
        )
    if dataset.format == "npy" and dataset.registered:
        from algorithms.io.datasets import geometry_side_file

        side = geometry_side_file(path)
        roots = [Path(root).resolve() for root in settings.allowed_roots]
        if side is not None and not any(side.resolve().is_relative_to(r) for r in roots):
            raise ValueError(
                f"{side.name} (the geometry beside the .npy) is outside the allowed roots"
            )
    if dataset.format != "npy":
        from algorithms.io.h5refs import unsafe_references

        roots = list(settings.allowed_roots) if dataset.registered else []
        unsafe = unsafe_references(path, roots)  # VirtualCycle is a ValueError too
        if unsafe:
            ref = unsafe[0].reference
            raise ValueError(f"{ref.where} is an HDF5 {ref.kind} {unsafe[0].reason}")


def run_job(job_id: str, settings: Settings) -> JobOutcome:
    """Execute one delivery of job ``job_id``; safe to call any number of times for one job."""
    from workers.pipelines.context import JobCancelled, JobContext

    store, storage = Store(settings.store_url), Storage(settings.data_dir)
    worker = worker_name()
    claim = store.claim(job_id, worker, settings.lease_seconds, settings.max_attempts)
    if claim == "leased":
        return JobOutcome(
            job_id=job_id, outcome="leased", lease_remaining_s=store.lease_remaining(job_id)
        )
    if claim == "exhausted":
        row = store.get_job(job_id)
        if row is not None and row.cancel_requested:  # the cancel is what was asked for
            err = {"type": "cancelled", "message": "cancel requested; its worker stopped"}
            if store.finish(job_id, "cancelled", error=err, retention_days=settings.retention_days):
                _after_final(store, storage, settings, job_id)
            return JobOutcome(job_id=job_id, outcome="cancelled")
        attempts = row.attempts if row else settings.max_attempts
        err = {"type": "WorkerLost", "message": f"the worker died {attempts} times; giving up"}
        if store.finish(job_id, "failed", error=err, retention_days=settings.retention_days):
            _after_final(store, storage, settings, job_id)
        return JobOutcome(job_id=job_id, outcome="exhausted", error=err)
    if claim != "claimed":
        return JobOutcome(job_id=job_id, outcome="duplicate" if claim == "final" else "missing")

    row = store.get_job(job_id)
    assert row is not None
    if row.cancel_requested:  # cancelled while its previous worker was dying
        store.finish(
            job_id,
            "cancelled",
            worker=worker,
            error={"type": "cancelled", "message": "cancel requested"},
        )
        return JobOutcome(job_id=job_id, outcome="cancelled")
    heartbeat = _Heartbeat(store, job_id, worker, settings.lease_seconds)
    heartbeat.start()
    progress = _Progress(store, job_id, settings, heartbeat)
    outdir = _outdir(storage, row)
    try:
        if row.parent_id:
            store.set_parent_running(row.parent_id)
        entry = find(row.algorithm, settings.diagnostics or None)
        if entry is None:
            raise ValueError(f"unknown algorithm {row.algorithm!r} on this worker")
        params = entry.params.model_validate(row.params)
        _check_server_paths(row.params, settings)
        dataset = store.get_dataset(row.dataset_id) if row.dataset_id else None
        if row.dataset_id and dataset is None:
            raise ValueError(f"dataset {row.dataset_id} no longer exists")
        if dataset is not None:
            _check_dataset_file(dataset, settings)
        # A previous, killed attempt may have left temporary files: start clean.
        shutil.rmtree(outdir, ignore_errors=True)
        ctx = JobContext(
            dataset_path=Path(dataset.path) if dataset else Path(),
            outdir=outdir,
            # The job's own geometry overrides the one given with the dataset (upload or
            # registration), which overrides the file's /tomoseg/geometry.
            geometry=row.geometry
            if row.geometry is not None
            else (dataset.geometry if dataset else None),
            progress=progress,
            resolve_reference=_resolver(store, storage),
            rows=(row.rows_lo, row.rows_hi)
            if row.rows_lo is not None and row.rows_hi is not None
            else None,
        )
        from workers.catalog import load_pipeline

        summary = load_pipeline(entry)(ctx, params) or {}
        if dataset is not None and row.geometry is None:  # a job geometry settles them anew
            summary = _with_dataset_warnings(summary, dataset.shape.get("warnings") or [])
        state, error = "succeeded", None
    except JobCancelled as exc:
        state, error, summary = "cancelled", {"type": "cancelled", "message": str(exc)}, None
    except Exception as exc:  # the job failed; the worker stays healthy
        log.info("job %s failed: %s", job_id, exc, exc_info=True)
        state, error, summary = "failed", error_record(exc), None
    finally:
        heartbeat.stopped.set()
    if heartbeat.lost or not store.renew(job_id, worker, settings.lease_seconds):
        # Another delivery took the job over (our lease lapsed): its run owns the output folder
        # and the outcome; this one must touch neither.
        return JobOutcome(job_id=job_id, outcome="duplicate")
    if state != "succeeded":
        shutil.rmtree(outdir, ignore_errors=True)
    listing = storage.artifacts(job_id) if state == "succeeded" and not row.parent_id else None
    final_progress = dict(progress.last or row.progress or {})
    if state == "succeeded":
        final_progress.update(fraction=1.0)
    recorded = store.finish(
        job_id,
        state,
        worker=worker,
        error=error,
        summary=_json_safe(summary),
        progress=final_progress,
        retention_days=settings.retention_days if not row.parent_id else 0.0,
        count_run=state == "succeeded",
        artifacts=listing,
    )
    if recorded:
        if row.parent_id:
            _slab_finished(store, storage, settings, row, state, error)
        else:
            _after_final(store, storage, settings, job_id)
    return JobOutcome(job_id=job_id, outcome=state, error=error)  # type: ignore[arg-type]


def _outdir(storage: Storage, row: JobRow) -> Path:
    if row.parent_id:
        return storage.job_dir(row.parent_id) / ".slabs" / row.id
    return storage.job_dir(row.id)


def _with_dataset_warnings(summary: dict[str, Any], found: list[str]) -> dict[str, Any]:
    """The upload's warnings first, then the job's own, each once.

    At upload the geometry was read from the file alone, so warnings that only hold without a
    request geometry (angles in radians without units) were found there; every job then passes
    the stored geometry on, and would not find them again.
    """
    notes = [*found, *(summary.get("warnings") or [])]
    if not notes:
        return summary
    return {**summary, "warnings": list(dict.fromkeys(notes))}


def _json_safe(summary: Any) -> dict[str, Any] | None:
    import json

    from algorithms.io.outputs import to_json_safe

    if summary is None:
        return None
    try:  # NaN and Inf become null: the API's JSON has no other spelling for them
        return json.loads(json.dumps(to_json_safe(summary), default=float, allow_nan=False))
    except (TypeError, ValueError):
        return {"repr": repr(summary)[:2000]}


def _after_final(store: Store, storage: Storage, settings: Settings, job_id: str) -> None:
    """Side effects of a top-level final state: deliver the webhook queued with that state."""
    row = store.get_job(job_id)
    if row is None or not row.webhook_url:
        return
    from workers.webhooks import deliver_in_background

    deliver_in_background(store, row, settings)


def _slab_finished(
    store: Store,
    storage: Storage,
    settings: Settings,
    child: JobRow,
    state: str,
    error: dict[str, Any] | None,
) -> None:
    """A slab ended: count it, fail the parent on an error, assemble when the last one is in."""
    parent_id = child.parent_id
    assert parent_id is not None
    parent = store.get_job(parent_id)
    if parent is None or parent.state in FINAL_STATES:
        return
    if state != "succeeded":
        final = "cancelled" if state == "cancelled" else "failed"
        err = dict(error or {}, slab=[child.rows_lo, child.rows_hi])
        if store.finish(parent_id, final, error=err, retention_days=settings.retention_days):
            store.request_cancel(parent_id)  # stops the sibling slabs
            storage.remove_job(parent_id)
            _after_final(store, storage, settings, parent_id)
        return
    done, total = store.slab_done(parent_id)
    store.record_progress(
        parent_id,
        {
            "fraction": done / max(1, total),
            "stage": "slabs",
            "iteration": done,
            "iterations": total,
            "message": "",
        },
        emit=True,
    )
    if done < total:
        return
    from workers.slabs import assemble

    try:
        summary = assemble(storage, parent_id, store.children(parent_id))
        final, err2 = "succeeded", None
    except Exception as exc:
        summary, final, err2 = None, "failed", error_record(exc)
    store.finish(
        parent_id,
        final,
        error=err2,
        summary=summary,
        progress={
            "fraction": 1.0,
            "stage": "slabs",
            "iteration": total,
            "iterations": total,
            "message": "",
        },
        retention_days=settings.retention_days,
        count_run=final == "succeeded",
        artifacts=storage.artifacts(parent_id) if final == "succeeded" else None,
    )
    _after_final(store, storage, settings, parent_id)


def run_job_json(job_id: str, settings_json: dict[str, Any]) -> dict[str, Any]:
    """Entry point of the local process pool (spawn): JSON in, JSON out."""
    settings = Settings.model_validate(settings_json)
    return run_job(job_id, settings).model_dump()
