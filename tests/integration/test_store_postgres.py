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
