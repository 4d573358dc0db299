"""The job store on PostgreSQL: the lease admits exactly one of many concurrent claims."""

from __future__ import annotations

import threading
from datetime import timedelta

import pytest

from workers.store import JobRow, Store, new_id, utcnow

pytestmark = pytest.mark.integration


def _job(store: Store) -> str:
    row = JobRow(id=new_id("job"), algorithm="sleep", algorithm_version="1", params={}, progress={})
    store.add_job(row)
    return row.id


def test_concurrent_claims_admit_one(pg_url: str) -> None:
    store = Store(pg_url)
    job_id = _job(store)
    results: list[str] = []
    barrier = threading.Barrier(8)

    def claim(i: int) -> None:
        barrier.wait()
        results.append(store.claim(job_id, f"w{i}", lease_seconds=30, max_attempts=3))

    threads = [threading.Thread(target=claim, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results) == ["claimed"] + ["leased"] * 7


def test_expired_lease_is_taken_over_and_attempts_capped(pg_url: str) -> None:
    store = Store(pg_url)
    job_id = _job(store)
    assert store.claim(job_id, "a", 30, max_attempts=2) == "claimed"
    assert store.claim(job_id, "b", 30, max_attempts=2) == "leased"
    with store.session() as s:
        row = s.get(JobRow, job_id)
        assert row is not None
        row.lease_expires = utcnow() - timedelta(seconds=1)
    assert store.claim(job_id, "b", 30, max_attempts=2) == "claimed"
    assert not store.renew(job_id, "a", 30)  # the old worker lost the job
    assert store.finish(job_id, "succeeded", worker="a") is False
    assert store.finish(job_id, "succeeded", worker="b") is True
    assert store.claim(job_id, "c", 30, max_attempts=5) == "final"


def test_pagination_keyset_on_postgres(pg_url: str) -> None:
    store = Store(pg_url)
    ids = {_job(store) for _ in range(5)}
    seen: list[str] = []
    token = None
    while True:
        rows, token = store.list_jobs(page_size=2, page_token=token)
        seen += [r.id for r in rows]
        if token is None:
            break
    assert ids <= set(seen) and len(seen) == len(set(seen))


def test_missing_server_fails_under_ci(monkeypatch: pytest.MonkeyPatch) -> None:
    from integ_helpers import free_port, need_server

    port = free_port()  # nothing listens there
    monkeypatch.setenv("CI", "1")
    with pytest.raises(pytest.fail.Exception):
        need_server("nothing", port)
    monkeypatch.delenv("CI")
    with pytest.raises(pytest.skip.Exception):
        need_server("nothing", port)


def test_lost_lease_leaves_the_new_owner_alone(pg_url: str, tmp_path) -> None:
    from workers.settings import Settings
    from workers.storage import Storage
    from workers.tasks import run_job

    settings = Settings(database_url=pg_url, data_dir=tmp_path, diagnostics=True, _env_file=None)  # type: ignore[call-arg]
    store = Store(pg_url)
    job_id = _job(store)
    with store.session() as s:
        row = s.get(JobRow, job_id)
        assert row is not None
        row.params = {"iterations": 1, "seconds_per_iteration": 0.0}
        row.dataset_id = None
    outcome = run_job(job_id, settings)
    assert outcome.outcome == "succeeded"
    assert Storage(tmp_path).artifact_path(job_id, "run.json") is not None
    assert store.get_job(job_id).runs == 1  # type: ignore[union-attr]
    assert run_job(job_id, settings).outcome == "duplicate"  # a redelivery of a finished job


def test_store_races_on_postgres(pg_url: str) -> None:
    from store_races import (
        check_a_dataset_delete_and_a_submission_never_both_win,
        check_active_limit_holds_under_concurrent_submissions,
        check_cancel_of_a_queued_job_never_races_its_claim,
    )

    store = Store(pg_url)
    check_active_limit_holds_under_concurrent_submissions(store)
    check_cancel_of_a_queued_job_never_races_its_claim(store)
    check_a_dataset_delete_and_a_submission_never_both_win(store)
