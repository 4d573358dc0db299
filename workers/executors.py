"""Two executors behind one interface: Celery over Redis, and a local spawn process pool."""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, Protocol

from workers.settings import Settings
from workers.store import Store

log = logging.getLogger(__name__)

PARENT_POLL_S = 1.0


def exit_when_orphaned(parent_pid: int) -> None:
    """Pool-process initializer: exit at once when the server process that spawned it is gone.

    A SIGKILLed server cannot stop its pool; an orphan would go on renewing its job's lease, so
    the next server could neither re-run the job nor trust the output folder. Exiting lets the
    lease lapse and the next server's supervisor requeue the job (one run at a time).
    """

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if os.getppid() != parent_pid:
                os._exit(70)  # no cleanup: the job store and the lease are the record

    threading.Thread(target=watch, daemon=True, name="tomoseg-orphan-watch").start()


class Executor(Protocol):
    """Where jobs run; the job store stays the record either way."""

    kind: str

    def submit(self, job_id: str, queue: str) -> None: ...

    def ping(self) -> None:
        """Raise when the executor (broker) is unreachable."""

    def queue_depth(self) -> dict[str, int]: ...

    def broker_epoch(self) -> str | None:
        """An id that changes when the broker restarted (messages may be lost); None if n/a."""

    def shutdown(self) -> None: ...


def _process_gone(proc: Any) -> bool:
    """Whether a pool process has ended. ``is_alive()`` cannot say: the pool's own manager
    thread reaps its processes after a shutdown, and a process reaped by another thread reads
    as alive for ever (``waitpid`` then fails and multiprocessing takes that for "running")."""
    if proc.exitcode is not None:
        return True
    try:
        os.kill(proc.pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    try:  # a zombie has ended; its parent has only not reaped it yet
        return Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return False


def _wait_gone(processes: list[Any], timeout: float) -> bool:
    """Wait up to ``timeout`` seconds for every process to end; whether they all did."""
    deadline = time.monotonic() + timeout
    while not all(_process_gone(p) for p in processes):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


class LocalExecutor:
    """A process pool (spawn start method) inside the ``tomoseg serve`` process."""

    kind = "local"

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._settings_json = settings.model_dump(mode="json")
        self._lock = threading.Lock()
        self._inflight: dict[Future, str] = {}
        self._pending = 0
        self._pool = self._new_pool()
        self._closed = False

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=self.settings.local_workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=exit_when_orphaned,
            initargs=(os.getpid(),),
        )

    def submit(self, job_id: str, queue: str = "cpu") -> None:
        from workers.tasks import run_job_json

        with self._lock:
            if self._closed:
                return
            future = self._pool.submit(run_job_json, job_id, self._settings_json)
            self._inflight[future] = job_id
        future.add_done_callback(self._done)

    def _done(self, future: Future) -> None:
        with self._lock:
            job_id = self._inflight.pop(future, None)
        if job_id is None or self._closed:
            return
        exc = future.exception()
        if isinstance(exc, BrokenProcessPool):
            # A pool process died (killed, out of memory): the store knows which job it held.
            self._recover(job_id)
        elif exc is not None:
            log.error("local job %s crashed outside the task: %s", job_id, exc)
        else:
            result = future.result()
            if result.get("outcome") == "leased":
                timer = threading.Timer(
                    result.get("lease_remaining_s", 1.0) + 0.5, self.submit, (job_id,)
                )
                timer.daemon = True
                timer.start()

    def _recover(self, job_id: str) -> None:
        with self._lock:
            if self._pool._broken:  # type: ignore[attr-defined]
                self._pool.shutdown(wait=False, cancel_futures=False)
                self._pool = self._new_pool()
        Store(self.settings.store_url).requeue(
            job_id, "local worker process died", only_expired=False
        )
        self.submit(job_id)

    def ping(self) -> None:
        if self._closed:
            raise RuntimeError("the local executor is shut down")

    def queue_depth(self) -> dict[str, int]:
        with self._lock:
            return {"local": len(self._inflight)}

    def broker_epoch(self) -> str | None:
        return None

    def shutdown(self) -> None:
        with self._lock:
            self._closed = True
            inflight = list(self._inflight.values())
        # A running job is abandoned; once its process is gone it goes back to the queue, so the
        # next start runs it at once instead of waiting for its lease to lapse.
        processes = list((getattr(self._pool, "_processes", None) or {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            if not _process_gone(proc):
                proc.terminate()
        _wait_gone(processes, 5.0)
        for proc in processes:  # deaf to SIGTERM (e.g. inside a compiled kernel): make sure
            if not _process_gone(proc):
                proc.kill()
        if not _wait_gone(processes, 2.0):
            return  # still there: leave its job to the lease check of the next start
        store = Store(self.settings.store_url)
        for job_id in inflight:
            store.requeue(job_id, "server stopped", only_expired=False, refund=True)


class CeleryExecutor:
    """Publish job ids to Redis queues ``cpu`` / ``gpu``; Celery workers run them."""

    kind = "celery"

    def __init__(self, settings: Settings) -> None:
        from workers.celery_app import make_celery

        self.settings = settings
        self.app = make_celery(settings)

    def submit(self, job_id: str, queue: str = "cpu") -> None:
        from workers.celery_app import TASK_NAME

        self.app.send_task(TASK_NAME, args=[job_id], queue=queue, retry=True)

    def _redis(self):  # noqa: ANN202 - a redis.Redis client
        import redis

        return redis.Redis.from_url(
            self.settings.broker_url or "", socket_timeout=2, socket_connect_timeout=2
        )

    def ping(self) -> None:
        self._redis().ping()

    def queue_depth(self) -> dict[str, int]:
        client = self._redis()
        return {q: int(client.llen(q)) for q in ("cpu", "gpu")}  # type: ignore[arg-type]

    def broker_epoch(self) -> str | None:
        info = self._redis().info("server")
        return str(info.get("run_id"))

    def shutdown(self) -> None:
        self.app.close()


def make_executor(settings: Settings) -> Executor:
    return CeleryExecutor(settings) if settings.broker_url else LocalExecutor(settings)
