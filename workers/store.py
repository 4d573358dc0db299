"""The job store: dataset, job and event records in SQL (SQLite by default, PostgreSQL) via SQLAlchemy.

The store, not Celery, is the record of every job. A job is claimed with a conditional UPDATE (the
lease) before it runs, so a redelivered message for a running or finished job exits at once.
"""

from __future__ import annotations

import base64
import json
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Engine,
    Float,
    ForeignKey,
    Integer,
    String,
    Text,
    UniqueConstraint,
    case,
    create_engine,
    delete,
    event,
    func,
    or_,
    select,
    text,
    update,
)
from sqlalchemy.engine import make_url
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker


class DatasetGone(LookupError):
    """The dataset of a new job no longer exists or is being deleted."""


class ActiveLimit(RuntimeError):
    """The owner already has the most active jobs allowed."""


ACTIVE_STATES = ("queued", "running", "cancelling")
FINAL_STATES = ("succeeded", "failed", "cancelled")
STATES = ACTIVE_STATES + FINAL_STATES


def utcnow() -> datetime:
    """Timezone-aware now (stored as UTC)."""
    return datetime.now(UTC)


def as_utc(value: datetime | None) -> datetime | None:
    """SQLite returns naive datetimes: read them as UTC."""
    if value is None:
        return None
    return value if value.tzinfo else value.replace(tzinfo=UTC)


def new_id(prefix: str) -> str:
    """A short unique id with a readable prefix, e.g. ``job_3f2a...``."""
    return f"{prefix}_{uuid.uuid4().hex[:20]}"


class Base(DeclarativeBase):
    type_annotation_map = {
        dict[str, Any]: JSON,
        list[dict[str, Any]]: JSON,
        datetime: DateTime(timezone=True),
    }


class DatasetRow(Base):
    __tablename__ = "datasets"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    owner: Mapped[str] = mapped_column(String(100), default="")
    filename: Mapped[str] = mapped_column(String(255))
    path: Mapped[str] = mapped_column(Text)  # absolute path of the file
    registered: Mapped[bool] = mapped_column(Boolean, default=False)  # True = not ours to delete
    format: Mapped[str] = mapped_column(String(40))
    shape: Mapped[dict[str, Any]] = mapped_column(JSON)  # {"shape": [...]} (JSON lists)
    dtype: Mapped[str] = mapped_column(String(20))
    size: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    geometry: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    created: Mapped[datetime] = mapped_column(default=utcnow)


class JobRow(Base):
    __tablename__ = "jobs"
    __table_args__ = (UniqueConstraint("owner", "idempotency_key", name="uq_job_idempotency"),)
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    owner: Mapped[str] = mapped_column(String(100), default="")
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    state: Mapped[str] = mapped_column(String(16), index=True, default="queued")
    algorithm: Mapped[str] = mapped_column(String(64))
    algorithm_version: Mapped[str] = mapped_column(String(32))
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    dataset_id: Mapped[str | None] = mapped_column(String(40), nullable=True)
    geometry: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    queue: Mapped[str] = mapped_column(String(16), default="cpu")
    created: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    started: Mapped[datetime | None] = mapped_column(nullable=True)
    finished: Mapped[datetime | None] = mapped_column(nullable=True)
    progress: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    error: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    summary: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    # The artifact listing (name, media_type, size, sha256), computed by the worker at the end.
    artifacts: Mapped[list[dict[str, Any]] | None] = mapped_column(JSON, nullable=True)
    webhook_url: Mapped[str | None] = mapped_column(Text, nullable=True)
    lease_owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_expires: Mapped[datetime | None] = mapped_column(nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    runs: Mapped[int] = mapped_column(
        Integer, default=0
    )  # completed pipeline runs (exactly-once check)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    # Scale-out: a slab child has a parent and a row range; a parent counts its slabs.
    parent_id: Mapped[str | None] = mapped_column(
        String(40), ForeignKey("jobs.id", ondelete="CASCADE"), nullable=True, index=True
    )
    rows_lo: Mapped[int | None] = mapped_column(Integer, nullable=True)
    rows_hi: Mapped[int | None] = mapped_column(Integer, nullable=True)
    slabs_total: Mapped[int] = mapped_column(Integer, default=0)
    slabs_done: Mapped[int] = mapped_column(Integer, default=0)
    expires: Mapped[datetime | None] = mapped_column(nullable=True)
    duration_s: Mapped[float | None] = mapped_column(Float, nullable=True)


class EventRow(Base):
    __tablename__ = "job_events"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(String(40), index=True)
    kind: Mapped[str] = mapped_column(String(16))  # "progress" | "state"
    data: Mapped[dict[str, Any]] = mapped_column(JSON)
    created: Mapped[datetime] = mapped_column(default=utcnow)


class WebhookRow(Base):
    """Outbox of webhook deliveries: written with the final state, so a dead worker loses none."""

    __tablename__ = "webhook_deliveries"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)  # webhook-id, same on retries
    job_id: Mapped[str] = mapped_column(String(40), index=True)
    url: Mapped[str] = mapped_column(Text)
    state: Mapped[str] = mapped_column(String(16), index=True, default="pending")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    claimed_until: Mapped[datetime | None] = mapped_column(nullable=True)
    next_attempt: Mapped[datetime] = mapped_column(default=utcnow)
    last_error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created: Mapped[datetime] = mapped_column(default=utcnow)
    delivered: Mapped[datetime | None] = mapped_column(nullable=True)


def _queue_webhook(session: Session, row: JobRow) -> None:
    if row.webhook_url and row.parent_id is None:
        session.add(WebhookRow(id=f"msg_{uuid.uuid4().hex}", job_id=row.id, url=row.webhook_url))


class PageTokenError(ValueError):
    """A page_token that this server did not issue."""


def encode_page_token(created: datetime, row_id: str, scope: str = "") -> str:
    """An opaque token for the page after (created, row_id) of the listing named ``scope``."""
    raw = json.dumps([created.isoformat(), row_id, scope]).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_page_token(token: str, scope: str = "") -> tuple[datetime, str]:
    """(created, row_id) of a token issued for the listing ``scope``; PageTokenError otherwise."""
    try:
        padded = token + "=" * (-len(token) % 4)
        created_s, row_id, token_scope = json.loads(base64.urlsafe_b64decode(padded.encode()))
        created = as_utc(datetime.fromisoformat(created_s))
        if not isinstance(row_id, str) or created is None:
            raise ValueError
    except Exception as exc:  # any malformed token is the client's error
        raise PageTokenError(
            f"page_token {token[:40]!r} is not a token this server issued"
        ) from exc
    if token_scope != scope:
        # A token continues the listing it came from only (same resource, same filter).
        raise PageTokenError(f"page_token {token[:40]!r} belongs to another listing")
    return created, row_id


_ENGINES: dict[str, Engine] = {}
_ENGINES_LOCK = threading.Lock()


def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    # WAL lets the API read while a worker process writes; busy_timeout waits instead of failing.
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.close()


def get_engine(url: str) -> Engine:
    """One engine per URL and process (tables created on first use)."""
    with _ENGINES_LOCK:
        engine = _ENGINES.get(url)
        if engine is None:
            if url.startswith("sqlite"):
                database = make_url(url).database
                if database and database != ":memory:":
                    Path(database).parent.mkdir(parents=True, exist_ok=True)
                engine = create_engine(
                    url, connect_args={"timeout": 30, "check_same_thread": False}
                )
                event.listen(engine, "connect", _sqlite_pragmas)
            else:
                engine = create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20)
            Base.metadata.create_all(engine)
            _ENGINES[url] = engine
        return engine


def dispose_engines() -> None:
    """Close pooled connections (after fork, or at shutdown)."""
    with _ENGINES_LOCK:
        for engine in _ENGINES.values():
            engine.dispose()
        _ENGINES.clear()


class Store:
    """Typed access to the records; every method is one short transaction."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = get_engine(url)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)

    @contextmanager
    def session(self, lock: bool = False) -> Iterator[Session]:
        """One transaction. ``lock``: a read-then-write that must not interleave with another
        writer. PostgreSQL gets that from the ``FOR UPDATE`` of the rows read; SQLite ignores
        ``FOR UPDATE`` and its driver begins a transaction only at the first write, so a
        claim could land between a cancel's read and its write: ``BEGIN IMMEDIATE`` takes the
        write lock first (readers carry on under WAL)."""
        with self._sessions.begin() as session:
            if lock and self.engine.dialect.name == "sqlite":
                session.connection().exec_driver_sql("BEGIN IMMEDIATE")
            yield session

    def _serialise(self, session: Session, key: str) -> None:
        """PostgreSQL: serialise transactions on ``key`` (rows not yet inserted cannot be
        locked); SQLite's ``BEGIN IMMEDIATE`` already serialises every locked session."""
        if self.engine.dialect.name == "postgresql":
            session.execute(text("SELECT pg_advisory_xact_lock(hashtext(:key))"), {"key": key})

    def ping(self) -> None:
        with self.engine.connect() as conn:
            conn.execute(text("SELECT 1"))

    # Datasets ----------------------------------------------------------------------------------
    def add_dataset(self, row: DatasetRow) -> DatasetRow:
        with self.session() as s:
            s.add(row)
        return row

    def get_dataset(self, dataset_id: str) -> DatasetRow | None:
        with self.session() as s:
            return s.get(DatasetRow, dataset_id)

    def list_datasets(
        self,
        owner: str | None = None,
        *,
        page_size: int = 50,
        page_token: str | None = None,
    ) -> tuple[list[DatasetRow], str | None]:
        """Newest first, keyset-paginated on (created, id) like the jobs listing."""
        q = select(DatasetRow)
        if owner is not None:
            q = q.where(DatasetRow.owner == owner)
        return self._page(q, DatasetRow, page_size, page_token, f"datasets|{owner}")

    def _page(
        self, q: Any, model: Any, page_size: int, page_token: str | None, scope: str
    ) -> tuple[list, str | None]:
        """One page of ``q`` newest first on (created, id), and the token of the next page."""
        if page_token:
            created, last_id = decode_page_token(page_token, scope)
            q = q.where(
                or_(
                    model.created < created,
                    (model.created == created) & (model.id < last_id),
                )
            )
        q = q.order_by(model.created.desc(), model.id.desc()).limit(page_size + 1)
        with self.session() as s:
            rows = list(s.scalars(q))
        if len(rows) > page_size:
            last = rows[page_size - 1]
            token = encode_page_token(as_utc(last.created) or utcnow(), last.id, scope)
            return rows[:page_size], token
        return rows, None

    def delete_dataset(self, dataset_id: str) -> None:
        with self.session() as s:
            row = s.get(DatasetRow, dataset_id)
            if row is not None:
                s.delete(row)

    def mark_deleting(self, dataset_id: str, deleting: bool = True) -> int:
        """Start (or undo) a dataset's deletion: the number of its queued or running jobs, and
        only when there are none the mark, atomically with ``add_job``'s check, so that a
        submission racing a DELETE either lands first (the DELETE then sees it: 409) or is
        refused (``DatasetGone``)."""
        with self.session(lock=True) as s:
            row = s.get(DatasetRow, dataset_id, with_for_update=True)
            if row is None:
                return 0
            active = 0
            if deleting:
                q = select(func.count()).where(
                    JobRow.dataset_id == dataset_id, JobRow.state.in_(ACTIVE_STATES)
                )
                active = int(s.scalar(q) or 0)
            if active == 0:
                shape = dict(row.shape or {})
                shape["deleting"] = deleting
                row.shape = shape
            return active

    # Jobs --------------------------------------------------------------------------------------
    def add_job(self, row: JobRow, max_active: int | None = None) -> JobRow:
        """Insert a job; a top-level one only while its dataset exists and is not being
        deleted (``DatasetGone``) and its owner has fewer than ``max_active`` active jobs
        (``ActiveLimit``), checked in the same locked transaction: concurrent submissions
        cannot all pass a count taken before any of them is inserted."""
        with self.session(lock=row.parent_id is None) as s:
            if row.parent_id is None:
                self._serialise(s, f"jobs|{row.owner}")
                if row.dataset_id is not None:
                    dataset = s.get(DatasetRow, row.dataset_id, with_for_update=True)
                    if dataset is None or (dataset.shape or {}).get("deleting"):
                        raise DatasetGone(row.dataset_id)
                if max_active is not None:
                    q = select(func.count()).where(
                        JobRow.owner == row.owner,
                        JobRow.state.in_(ACTIVE_STATES),
                        JobRow.parent_id.is_(None),
                    )
                    if int(s.scalar(q) or 0) >= max_active:
                        raise ActiveLimit(max_active)
            s.add(row)
            s.add(EventRow(job_id=row.id, kind="state", data={"state": row.state}))
        return row

    def get_job(self, job_id: str) -> JobRow | None:
        with self.session() as s:
            return s.get(JobRow, job_id)

    def find_idempotent(self, owner: str, key: str) -> JobRow | None:
        with self.session() as s:
            q = select(JobRow).where(JobRow.owner == owner, JobRow.idempotency_key == key)
            return s.scalars(q).first()

    def list_jobs(
        self,
        *,
        state: str | tuple[str, ...] | None = None,
        owner: str | None = None,
        page_size: int = 50,
        page_token: str | None = None,
    ) -> tuple[list[JobRow], str | None]:
        """Newest first, keyset-paginated on (created, id); returns the page and the next token.
        ``state``: one state or several (any of them)."""
        q = select(JobRow).where(JobRow.parent_id.is_(None))
        states = (state,) if isinstance(state, str) else state
        if states:
            q = q.where(JobRow.state.in_(states))
        if owner is not None:
            q = q.where(JobRow.owner == owner)
        scope = f"jobs|{','.join(states) if states else None}|{owner}"
        return self._page(q, JobRow, page_size, page_token, scope)

    def count_active_on_dataset(self, dataset_id: str) -> int:
        """Jobs (slab children included) still queued or running on ``dataset_id``."""
        with self.session() as s:
            q = select(func.count()).where(
                JobRow.dataset_id == dataset_id, JobRow.state.in_(ACTIVE_STATES)
            )
            return int(s.scalar(q) or 0)

    def counts_by_state(self) -> dict[str, int]:
        with self.session() as s:
            q = (
                select(JobRow.state, func.count())
                .where(JobRow.parent_id.is_(None))
                .group_by(JobRow.state)
            )
            found = {state: int(n) for state, n in s.execute(q)}
        return {state: found.get(state, 0) for state in STATES}

    def durations(self) -> list[float]:
        with self.session() as s:
            q = select(JobRow.duration_s).where(JobRow.duration_s.is_not(None))
            return [float(d) for d in s.scalars(q) if d is not None]

    def jobs_in_states(self, states: tuple[str, ...], queue_children: bool = True) -> list[JobRow]:
        with self.session() as s:
            q = select(JobRow).where(JobRow.state.in_(states))
            if not queue_children:
                q = q.where(JobRow.parent_id.is_(None))
            return list(s.scalars(q.order_by(JobRow.created)))

    def children(self, parent_id: str) -> list[JobRow]:
        with self.session() as s:
            q = select(JobRow).where(JobRow.parent_id == parent_id).order_by(JobRow.rows_lo)
            return list(s.scalars(q))

    def delete_job(self, job_id: str) -> None:
        with self.session() as s:
            for child in s.scalars(select(JobRow).where(JobRow.parent_id == job_id)):
                s.delete(child)
            s.flush()
            row = s.get(JobRow, job_id)
            if row is not None:
                s.delete(row)
            s.execute(delete(EventRow).where(EventRow.job_id == job_id))

    # The lease ---------------------------------------------------------------------------------
    def claim(self, job_id: str, worker: str, lease_seconds: float, max_attempts: int) -> str:
        """Take the job for ``worker``: "claimed", or why not ("final", "leased", "exhausted", "missing").

        A conditional UPDATE: only a queued job, or a running one whose lease has expired (its
        worker died), can be claimed, so two deliveries of one message never both run it.
        """
        now = utcnow()
        with self.session() as s:
            result = s.execute(
                update(JobRow)
                .where(
                    JobRow.id == job_id,
                    JobRow.attempts < max_attempts,
                    or_(
                        JobRow.state == "queued",
                        (JobRow.state.in_(("running", "cancelling")))
                        & (JobRow.lease_expires < now),
                    ),
                )
                .values(
                    state="running",
                    lease_owner=worker,
                    lease_expires=now + timedelta(seconds=lease_seconds),
                    attempts=JobRow.attempts + 1,
                    started=func.coalesce(JobRow.started, now),
                    progress={"fraction": 0.0, "stage": "starting", "message": ""},
                )
                .execution_options(synchronize_session=False)
            )
            if result.rowcount == 1:  # type: ignore[attr-defined]
                s.add(EventRow(job_id=job_id, kind="state", data={"state": "running"}))
                return "claimed"
            row = s.get(JobRow, job_id)
            if row is None:
                return "missing"
            if row.state in FINAL_STATES:
                return "final"
            lease_live = row.state in ("running", "cancelling") and (
                row.lease_expires is not None and (as_utc(row.lease_expires) or now) >= now
            )
            if lease_live:
                # a duplicate delivery while the run is healthy, whatever its attempt count:
                # only a claimable job (queued, or its lease lapsed) can run out of attempts
                return "leased"
            if row.attempts >= max_attempts:
                return "exhausted"
            return "leased"

    def lease_remaining(self, job_id: str) -> float:
        row = self.get_job(job_id)
        if row is None or row.lease_expires is None:
            return 0.0
        return max(0.0, ((as_utc(row.lease_expires) or utcnow()) - utcnow()).total_seconds())

    def renew(self, job_id: str, worker: str, lease_seconds: float) -> bool:
        """Extend the lease; False when the worker no longer owns the job."""
        with self.session() as s:
            result = s.execute(
                update(JobRow)
                .where(JobRow.id == job_id, JobRow.lease_owner == worker)
                .values(lease_expires=utcnow() + timedelta(seconds=lease_seconds))
                .execution_options(synchronize_session=False)
            )
            return result.rowcount == 1  # type: ignore[attr-defined]

    def record_progress(self, job_id: str, progress: dict[str, Any], emit: bool) -> bool:
        """Store progress (and an event when ``emit``); returns True when cancel was requested."""
        with self.session() as s:
            s.execute(
                update(JobRow)
                .where(JobRow.id == job_id)
                .values(progress=progress)
                .execution_options(synchronize_session=False)
            )
            if emit:
                s.add(EventRow(job_id=job_id, kind="progress", data=progress))
            flag = s.scalar(select(JobRow.cancel_requested).where(JobRow.id == job_id))
        return bool(flag)

    def cancel_requested(self, job_id: str) -> bool:
        with self.session() as s:
            return bool(s.scalar(select(JobRow.cancel_requested).where(JobRow.id == job_id)))

    def finish(
        self,
        job_id: str,
        state: str,
        *,
        worker: str | None = None,
        error: dict[str, Any] | None = None,
        summary: dict[str, Any] | None = None,
        progress: dict[str, Any] | None = None,
        retention_days: float = 0.0,
        count_run: bool = False,
        artifacts: list[dict[str, Any]] | None = None,
    ) -> bool:
        """Record a final state once (only from a non-final state, and only by the lease owner)."""
        now = utcnow()
        with self.session(lock=True) as s:
            row = s.get(JobRow, job_id, with_for_update=True)
            if row is None or row.state in FINAL_STATES:
                return False
            if worker is not None and row.lease_owner != worker:
                return False
            row.state = state
            row.finished = now
            row.error = error
            row.summary = summary
            row.artifacts = artifacts
            row.lease_owner = None
            if progress is not None:
                row.progress = progress
            if count_run:
                row.runs = (row.runs or 0) + 1
            started = as_utc(row.started)
            row.duration_s = (now - started).total_seconds() if started else None
            if retention_days > 0:
                row.expires = now + timedelta(days=retention_days)
            data: dict[str, Any] = {"state": state}
            if error:
                data["error"] = error
            s.add(EventRow(job_id=job_id, kind="state", data=data))
            _queue_webhook(s, row)
        return True

    def request_cancel(self, job_id: str) -> JobRow | None:
        """Queued jobs are cancelled at once; running ones get the flag and go to ``cancelling``."""
        with self.session(lock=True) as s:
            row = s.get(JobRow, job_id, with_for_update=True)
            if row is None:
                return None
            if row.state == "queued":
                row.state = "cancelled"
                row.finished = utcnow()
                row.error = {"type": "cancelled", "message": "cancelled before it started"}
                s.add(EventRow(job_id=job_id, kind="state", data={"state": "cancelled"}))
                _queue_webhook(s, row)
            elif row.state == "running":
                row.state = "cancelling"
                row.cancel_requested = True
                s.add(EventRow(job_id=job_id, kind="state", data={"state": "cancelling"}))
            still_running = False
            for child in s.scalars(select(JobRow).where(JobRow.parent_id == job_id)):
                if child.state == "queued":
                    child.state = "cancelled"
                    child.finished = utcnow()
                elif child.state in ("running", "cancelling"):
                    child.cancel_requested = True
                    still_running = True
            if row.slabs_total and row.state == "cancelling" and not still_running:
                # No slab is running to report the cancel: the parent ends here.
                row.state = "cancelled"
                row.finished = utcnow()
                row.error = {"type": "cancelled", "message": "cancel requested"}
                s.add(EventRow(job_id=job_id, kind="state", data={"state": "cancelled"}))
                _queue_webhook(s, row)
            return row

    def requeue(
        self, job_id: str, reason: str, only_expired: bool = True, refund: bool = False
    ) -> bool:
        """Put a running job whose worker died (lease expired, or known dead) back in the queue.

        ``refund``: the run was stopped on purpose (a graceful server stop), not lost, so it
        does not count against ``max_attempts``; routine restarts then never fail a job.
        """
        cond: Any = JobRow.state.in_(("running", "cancelling"))
        if only_expired:
            cond = cond & (JobRow.lease_expires < utcnow())
        values: dict[str, Any] = {
            "state": "queued",
            "lease_owner": None,
            "lease_expires": None,
            # the abandoned run's progress would read as if the job were still at it
            "progress": {"fraction": 0.0, "stage": "queued", "message": reason},
        }
        if refund:
            values["attempts"] = case((JobRow.attempts > 0, JobRow.attempts - 1), else_=0)
        with self.session() as s:
            result = s.execute(
                update(JobRow)
                .where(JobRow.id == job_id, cond)
                .values(**values)
                .execution_options(synchronize_session=False)
            )
            if result.rowcount == 1:  # type: ignore[attr-defined]
                s.add(
                    EventRow(
                        job_id=job_id, kind="state", data={"state": "queued", "reason": reason}
                    )
                )
                return True
            return False

    def slab_done(self, parent_id: str) -> tuple[int, int]:
        """Count one finished slab atomically; returns (done, total)."""
        with self.session() as s:
            s.execute(
                update(JobRow)
                .where(JobRow.id == parent_id)
                .values(slabs_done=JobRow.slabs_done + 1)
                .execution_options(synchronize_session=False)
            )
            row = s.get(JobRow, parent_id)
            assert row is not None
            return row.slabs_done, row.slabs_total

    def set_parent_running(self, parent_id: str) -> None:
        now = utcnow()
        with self.session() as s:
            result = s.execute(
                update(JobRow)
                .where(JobRow.id == parent_id, JobRow.state == "queued")
                .values(state="running", started=now)
                .execution_options(synchronize_session=False)
            )
            if result.rowcount == 1:  # type: ignore[attr-defined]
                s.add(EventRow(job_id=parent_id, kind="state", data={"state": "running"}))

    def add_event(self, job_id: str, kind: str, data: dict[str, Any]) -> None:
        with self.session() as s:
            s.add(EventRow(job_id=job_id, kind=kind, data=data))

    def events_after(self, job_id: str, after: int, limit: int = 200) -> list[EventRow]:
        with self.session() as s:
            q = (
                select(EventRow)
                .where(EventRow.job_id == job_id, EventRow.id > after)
                .order_by(EventRow.id)
                .limit(limit)
            )
            return list(s.scalars(q))

    # Webhook outbox ----------------------------------------------------------------------------
    def pending_webhooks(
        self, job_id: str | None = None, due_only: bool = True
    ) -> list[WebhookRow]:
        """Deliveries still owed (by default only those whose retry time has come)."""
        with self.session() as s:
            q = select(WebhookRow).where(WebhookRow.state == "pending")
            if due_only:
                q = q.where(WebhookRow.next_attempt <= utcnow())
            if job_id is not None:
                q = q.where(WebhookRow.job_id == job_id)
            return list(s.scalars(q.order_by(WebhookRow.created)))

    def claim_webhook(self, msg_id: str, seconds: float) -> bool:
        """Take one delivery for ``seconds`` (a conditional update: one sender at a time)."""
        now = utcnow()
        with self.session() as s:
            result = s.execute(
                update(WebhookRow)
                .where(
                    WebhookRow.id == msg_id,
                    WebhookRow.state == "pending",
                    or_(WebhookRow.claimed_until.is_(None), WebhookRow.claimed_until < now),
                )
                .values(claimed_until=now + timedelta(seconds=seconds))
                .execution_options(synchronize_session=False)
            )
            return bool(result.rowcount == 1)  # type: ignore[attr-defined]

    def webhook_attempted(
        self, msg_id: str, *, delivered: bool, error: str | None, max_attempts: int, retry_s: float
    ) -> None:
        """Record one attempt: delivered, failed for good, or pending again after ``retry_s``."""
        with self.session() as s:
            row = s.get(WebhookRow, msg_id, with_for_update=True)
            if row is None or row.state != "pending":
                return
            row.attempts = (row.attempts or 0) + 1
            row.last_error = error
            row.claimed_until = None
            if delivered:
                row.state, row.delivered = "delivered", utcnow()
            elif row.attempts >= max_attempts:
                row.state = "failed"
            else:
                row.next_attempt = utcnow() + timedelta(seconds=retry_s)

    def get_webhook(self, msg_id: str) -> WebhookRow | None:
        with self.session() as s:
            return s.get(WebhookRow, msg_id)

    def expired_jobs(self, now: datetime | None = None) -> list[JobRow]:
        with self.session() as s:
            q = select(JobRow).where(
                JobRow.expires.is_not(None),
                JobRow.expires < (now or utcnow()),
                JobRow.parent_id.is_(None),
            )
            return list(s.scalars(q))
