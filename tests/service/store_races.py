"""Races between concurrent store operations, run on SQLite here and on PostgreSQL in integration."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from workers.store import ActiveLimit, DatasetGone, DatasetRow, JobRow, Store, new_id


def run_together(actions: list[Callable[[], Any]]) -> list[Any]:
    """Run ``actions`` in threads released at once; each result, or the exception it raised."""
    barrier = threading.Barrier(len(actions))
    results: list[Any] = [None] * len(actions)

    def run(i: int) -> None:
        barrier.wait()
        try:
            results[i] = actions[i]()
        except Exception as exc:  # noqa: BLE001 - the outcome under test
            results[i] = exc

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(actions))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results


def _dataset(store: Store) -> str:
    row = DatasetRow(
        id=new_id("ds"),
        owner="k",
        filename="a.h5",
        path="/x/a.h5",
        format="dxchange",
        shape={"shape": [8, 16]},
        dtype="float32",
        size=1,
        sha256="0" * 64,
        geometry={},
    )
    store.add_dataset(row)
    return row.id


def job_row(dataset_id: str | None = None, **fields: Any) -> JobRow:
    """A diagnostic ``sleep`` job of owner ``k``, queued unless ``fields`` say otherwise."""
    values: dict[str, Any] = {
        "id": new_id("job"),
        "owner": "k",
        "algorithm": "sleep",
        "algorithm_version": "1",
        "params": {},
        "progress": {},
        "dataset_id": dataset_id,
        "state": "queued",
    }
    return JobRow(**(values | fields))


def check_active_limit_holds_under_concurrent_submissions(store: Store) -> None:
    results = run_together([lambda: store.add_job(job_row(), max_active=3) for _ in range(16)])
    accepted = [r for r in results if isinstance(r, JobRow)]
    assert len(accepted) == 3, results
    assert all(isinstance(r, ActiveLimit) for r in results if not isinstance(r, JobRow))


def check_cancel_of_a_queued_job_never_races_its_claim(store: Store, rounds: int = 30) -> None:
    for _ in range(rounds):
        job = store.add_job(job_row())
        cancel, claim = run_together(
            [
                lambda job_id=job.id: store.request_cancel(job_id),
                lambda job_id=job.id: store.claim(job_id, "w", 30, 3),
            ]
        )
        final = store.get_job(job.id)
        assert final is not None
        if claim == "claimed":  # it started: the cancel reached a running job
            assert final.state == "cancelling" and final.cancel_requested, (cancel, claim)
        else:  # cancelled before it started: never claimed, never run
            assert final.state == "cancelled" and final.attempts == 0, (claim, final.state)


def check_a_dataset_delete_and_a_submission_never_both_win(store: Store, rounds: int = 20) -> None:
    for _ in range(rounds):
        dataset_id = _dataset(store)
        results = run_together(
            [lambda ds=dataset_id: store.mark_deleting(ds)]
            + [lambda ds=dataset_id: store.add_job(job_row(ds)) for _ in range(3)]
        )
        active, added = results[0], [r for r in results[1:] if isinstance(r, JobRow)]
        if active == 0:  # the DELETE goes on: no job got in before or after it
            assert added == [], results
        else:  # the DELETE is refused (409): it saw a job that got in first
            assert 1 <= active <= len(added), results
        assert all(isinstance(r, (JobRow, DatasetGone)) for r in results[1:]), results
