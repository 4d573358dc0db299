"""The supervisor and submission when the broker fails: nothing stuck, nothing half-submitted."""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from store_races import job_row
from svc_helpers import assert_problem, upload, write_dx

from workers.settings import Settings
from workers.store import JobRow, Store, utcnow
from workers.supervisor import Supervisor, recover_on_start


class FlakyBroker:
    """An executor whose first ``failures`` publishes raise, as a broker out of reach does."""

    kind = "celery"

    def __init__(self, failures: int) -> None:
        self.failures, self.sent = failures, []

    def submit(self, job_id: str, queue: str) -> None:
        if self.failures > 0:
            self.failures -= 1
            raise ConnectionError("broker unreachable")
        self.sent.append(job_id)

    def ping(self) -> None: ...

    def queue_depth(self) -> dict[str, int]:
        return {}

    def broker_epoch(self) -> str | None:
        return None

    def shutdown(self) -> None: ...


def _lapsed(store: Store, cancel: bool = False) -> str:
    """A job whose worker died: running (or cancelling), its lease lapsed 5 s ago."""
    row = job_row(
        state="cancelling" if cancel else "running",
        attempts=1,
        lease_owner="dead-worker",
        lease_expires=utcnow() - timedelta(seconds=5),
        cancel_requested=cancel,
    )
    store.add_job(row)
    return row.id


def test_a_requeue_whose_publish_fails_is_published_at_a_later_tick(settings: Settings) -> None:
    broker = FlakyBroker(failures=1)
    supervisor = Supervisor(settings, broker)
    job_id = _lapsed(supervisor.store)
    supervisor.tick()  # requeued, but the publish failed
    assert supervisor.store.get_job(job_id).state == "queued" and broker.sent == []
    supervisor.tick()
    assert broker.sent == [job_id]


def test_a_cancelling_job_whose_worker_died_ends_cancelled(settings: Settings) -> None:
    supervisor = Supervisor(settings, FlakyBroker(failures=0))
    job_id = _lapsed(supervisor.store, cancel=True)
    supervisor.tick()
    job = supervisor.store.get_job(job_id)
    assert job.state == "cancelled" and job.attempts == 1  # no attempt spent to cancel it
    restarted = _lapsed(supervisor.store, cancel=True)
    recover_on_start(supervisor.store, FlakyBroker(failures=0))
    assert supervisor.store.get_job(restarted).state == "cancelled"


def test_a_cancel_on_the_last_attempt_ends_cancelled_not_failed(settings: Settings) -> None:
    from workers.tasks import run_job

    store = Store(settings.store_url)
    job_id = _lapsed(store, cancel=True)
    with store.session() as s:
        s.get(JobRow, job_id).attempts = settings.max_attempts
    outcome = run_job(job_id, settings)
    assert outcome.outcome == "cancelled" and store.get_job(job_id).state == "cancelled"


def test_a_submission_the_broker_does_not_take_is_503_and_withdrawn(
    settings: Settings, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from service.main import create_app
    from workers.executors import LocalExecutor

    def unreachable(*_: Any, **__: Any) -> None:
        raise ConnectionError("broker unreachable")

    with TestClient(create_app(settings)) as client:
        dataset = upload(client, write_dx(tmp_path / "a.h5")).json()
        monkeypatch.setattr(LocalExecutor, "submit", unreachable)
        body = {"dataset_id": dataset["id"], "algorithm": "sleep", "params": {}}
        response = client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "k1"})
        assert_problem(response, 503, "nothing was submitted")
        assert response.headers["retry-after"] == "5"
        assert client.get("/v1/jobs").json()["items"] == []
        monkeypatch.undo()
        retried = client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "k1"})
        assert retried.status_code == 202 and "idempotent-replayed" not in retried.headers


def test_a_pool_process_reaped_by_another_thread_counts_as_gone() -> None:
    """The pool's manager thread reaps its processes at shutdown; multiprocessing then reports
    them alive for ever, which made a stop leave its jobs running (1 stop in 5 or 10)."""
    import multiprocessing
    import os
    import threading
    import time

    from workers.executors import _process_gone

    proc = multiprocessing.get_context("fork").Process(target=time.sleep, args=(0.05,))
    proc.start()
    reaper = threading.Thread(target=os.waitpid, args=(proc.pid, 0))
    reaper.start()
    reaper.join(timeout=5)
    assert proc.is_alive()  # what multiprocessing says of a process reaped elsewhere
    assert _process_gone(proc)
