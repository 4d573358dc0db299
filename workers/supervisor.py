"""The supervisor thread of the API process: requeues jobs of dead workers, resends after a broker
restart, delivers webhooks a dead worker left owed, prunes expired artifacts (retention) and
abandoned upload folders."""

from __future__ import annotations

import logging
import threading
import time

from workers.executors import Executor
from workers.settings import Settings
from workers.storage import Storage
from workers.store import Store, utcnow

log = logging.getLogger(__name__)


def prune_expired(store: Store, storage: Storage) -> int:
    """Remove the artifacts of jobs past their expiry (records stay, marked pruned)."""
    pruned = 0
    for row in store.expired_jobs():
        storage.remove_job(row.id)
        with store.session() as s:
            from workers.store import JobRow

            job = s.get(JobRow, row.id)
            if job is not None:
                job.expires = None
                job.artifacts = []
                job.summary = dict(job.summary or {}, artifacts_pruned=utcnow().isoformat())
        pruned += 1
    return pruned


ORPHAN_UPLOAD_AGE_S = 3600.0  # an upload folder untouched this long, with no record, is dead


def prune_orphan_uploads(store: Store, storage: Storage, older_than_s: float) -> int:
    """Remove dataset folders that no record names and nothing has written to for a while: what
    an upload leaves when the server is killed mid-stream (its ``.upload.part``)."""
    removed = 0
    root = storage.root / "datasets"
    cutoff = time.time() - older_than_s
    for folder in sorted(root.iterdir()) if root.is_dir() else []:
        if not folder.is_dir() or store.get_dataset(folder.name) is not None:
            continue
        try:
            newest = max([folder.stat().st_mtime, *(p.stat().st_mtime for p in folder.iterdir())])
        except OSError:
            continue  # removed meanwhile, or unreadable: look again next time
        if newest < cutoff and store.get_dataset(folder.name) is None:
            storage.remove_dataset(folder.name)
            log.info("removed the abandoned upload folder %s", folder.name)
            removed += 1
    return removed


TUS_UPLOAD_EXPIRY_S = 7 * 86400.0  # an unfinished tus upload untouched this long is dropped


def prune_stale_tus_uploads(storage: Storage, older_than_s: float) -> int:
    """Remove unfinished tus uploads (``uploads/<id>`` and its ``.json``) nobody has resumed for
    ``older_than_s``: a client that gave up would otherwise leave its partial file for ever."""
    root = storage.root / "uploads"
    cutoff = time.time() - older_than_s
    removed = 0
    for meta in sorted(root.glob("*.json")) if root.is_dir() else []:
        data = meta.with_suffix("")
        try:
            newest = max(p.stat().st_mtime for p in (meta, data) if p.exists())
        except (OSError, ValueError):
            continue
        if newest < cutoff:
            data.unlink(missing_ok=True)
            meta.unlink(missing_ok=True)
            meta.with_suffix(".lock").unlink(missing_ok=True)
            log.info("removed the stale tus upload %s", data.name)
            removed += 1
    return removed


def recover_on_start(store: Store, executor: Executor, retention_days: float = 0.0) -> int:
    """After a restart of a local deployment: queue again the jobs whose worker is gone.

    A job whose lease has lapsed is requeued now. One whose lease is still live may belong to a
    pool process of a killed server that has not noticed yet (it exits within a second, see
    ``exit_when_orphaned``); the supervisor requeues it when that lease lapses, so a job never
    runs twice at once.
    """
    count = 0
    for row in store.jobs_in_states(("running", "cancelling")):
        if row.cancel_requested and row.parent_id is None:
            store.finish(
                row.id, "cancelled", error=CANCELLED_WORKER_LOST, retention_days=retention_days
            )
            continue
        store.requeue(row.id, "server restarted")
    for row in store.jobs_in_states(("queued",)):
        if row.slabs_total == 0:
            executor.submit(row.id, row.queue)
            count += 1
    return count


CANCELLED_WORKER_LOST = {"type": "cancelled", "message": "cancel requested; its worker stopped"}


class Supervisor(threading.Thread):
    """Periodic housekeeping; every action is a conditional update, so several API processes agree."""

    def __init__(self, settings: Settings, executor: Executor) -> None:
        super().__init__(daemon=True, name="tomoseg-supervisor")
        self.settings, self.executor = settings, executor
        self.store, self.storage = Store(settings.store_url), Storage(settings.data_dir)
        self.stopped = threading.Event()
        self.interval = max(0.5, min(5.0, settings.lease_seconds / 3))
        self._epoch: str | None = None
        self._last_prune = -float("inf")  # the first tick prunes
        self._webhooks: threading.Thread | None = None
        self._unsent: dict[str, str] = {}  # job id -> queue, for publishes that failed

    def run(self) -> None:
        # Learn the broker's epoch at once: a restart before the first tick would go unnoticed.
        try:
            self._check_broker()
        except Exception:
            log.warning("supervisor broker check failed", exc_info=True)
        while not self.stopped.wait(self.interval):
            try:
                self.tick()
            except Exception:
                log.warning("supervisor tick failed", exc_info=True)

    def tick(self) -> None:
        now = utcnow()
        for row in self.store.jobs_in_states(("running", "cancelling")):
            if row.slabs_total or row.lease_expires is None:
                continue  # a slab parent has no lease; its children do
            expires = (
                row.lease_expires
                if row.lease_expires.tzinfo
                else row.lease_expires.replace(tzinfo=now.tzinfo)
            )
            if expires >= now:
                continue
            if row.cancel_requested and row.parent_id is None:
                # its worker died after the cancel: the job ends cancelled, rather than going
                # back to queued and spending an attempt only to be cancelled at its next claim
                if self.store.finish(
                    row.id,
                    "cancelled",
                    error=CANCELLED_WORKER_LOST,
                    retention_days=self.settings.retention_days,
                ):
                    log.warning("job %s lost its worker while cancelling; cancelled", row.id)
                continue
            if self.store.requeue(row.id, "lease expired: worker lost"):
                log.warning("job %s lost its worker; queued again", row.id)
                self._unsent[row.id] = row.queue
        for job_id, queue in list(self._unsent.items()):  # new, or failed before: published
            current = self.store.get_job(job_id)
            self._unsent.pop(job_id, None)
            if current is not None and current.state == "queued":
                self._publish(job_id, queue)
        self._check_broker()
        self._resend_webhooks()
        if time.monotonic() - self._last_prune > self.settings.prune_interval_s:
            self._last_prune = time.monotonic()
            if self.settings.retention_days > 0:
                prune_expired(self.store, self.storage)
            prune_orphan_uploads(self.store, self.storage, ORPHAN_UPLOAD_AGE_S)
            prune_stale_tus_uploads(self.storage, TUS_UPLOAD_EXPIRY_S)

    def _publish(self, job_id: str, queue: str) -> None:
        """Hand a job to the executor; a failure (broker unreachable) is retried next tick, so a
        requeued job never waits for a broker restart that may not come."""
        try:
            self.executor.submit(job_id, queue)
        except Exception:
            log.warning("could not publish job %s; retrying", job_id, exc_info=True)
            self._unsent[job_id] = queue

    def _check_broker(self) -> None:
        try:
            epoch = self.executor.broker_epoch()
        except Exception:
            return  # broker down: /readyz says so; resend when it is back
        if epoch is None:
            return
        if self._epoch is not None and epoch != self._epoch:
            # The broker restarted (Redis without persistence loses queued messages): resend every
            # queued job; a message that survived only yields a duplicate that exits at once.
            for row in self.store.jobs_in_states(("queued",)):
                if row.slabs_total == 0:
                    self._publish(row.id, row.queue)
            log.warning("broker restarted: queued jobs sent again")
        self._epoch = epoch

    def _resend_webhooks(self) -> None:
        # Owed deliveries (their sender died, or a retry is due) go out on one side thread, so a
        # slow receiver never delays the lease checks.
        if not self.settings.webhook_secret or (self._webhooks and self._webhooks.is_alive()):
            return
        from workers.webhooks import deliver_pending

        self._webhooks = threading.Thread(
            target=deliver_pending,
            args=(self.store, self.settings),
            daemon=True,
            name="tomoseg-webhook-resend",
        )
        self._webhooks.start()

    def stop(self) -> None:
        self.stopped.set()
