"""The job lifecycle on the local executor: run, artifacts, Range, idempotency, pages, cancel, failure, SSE."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from svc_helpers import geometry_2d, submit_job, wait_state, write_dx

from workers.settings import Settings


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """One app (one spawned worker process) for the lifecycle tests: spawning costs seconds."""
    from service.main import create_app

    root = tmp_path_factory.mktemp("shared")
    settings = Settings(
        data_dir=root / "data",
        diagnostics=True,
        lease_seconds=5.0,
        progress_interval_s=0.0,
        _env_file=None,  # type: ignore[call-arg]
    )
    with TestClient(create_app(settings)) as client:
        with open(write_dx(root / "scan.h5"), "rb") as fh:
            ds = client.post("/v1/datasets", files={"file": ("scan.h5", fh)}).json()
        yield client, ds, settings


def submit(
    client: TestClient,
    dataset_id: str,
    algorithm: str = "sleep",
    headers: Any = None,
    **params: Any,
) -> dict[str, Any]:
    return submit_job(client, dataset_id, algorithm, params, headers=headers)


def test_api_process_never_imports_torch(tmp_path: Path) -> None:
    code = (
        "import sys\n"
        "from fastapi.testclient import TestClient\n"
        "from workers.settings import Settings\n"
        "from service.main import create_app\n"
        f"app = create_app(Settings(data_dir={str(tmp_path)!r}, _env_file=None))\n"
        "with TestClient(app) as c:\n"
        "    assert c.get('/v1/algorithms').status_code == 200\n"
        "    c.get('/openapi.json')\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"


def test_algorithms_publish_schemas(client: TestClient) -> None:
    items = {a["name"]: a for a in client.get("/v1/algorithms").json()["items"]}
    assert "sleep" in items
    schema = items["sleep"]["params_schema"]
    assert schema["properties"]["iterations"]["default"] == 3
    assert schema.get("additionalProperties") is False


def test_job_runs_and_serves_artifacts_with_range(shared: Any) -> None:
    client, dataset, _ = shared
    job = submit(client, dataset["id"], iterations=2, seconds_per_iteration=0.05, output_bytes=5000)
    assert job["state"] == "queued"
    done = wait_state(client, job["id"], ("succeeded", "failed"))
    assert done["state"] == "succeeded", done
    assert done["progress"]["fraction"] == 1.0 and done["started"] and done["finished"]
    names = {a["name"] for a in done["artifacts"]}
    assert names == {"result.bin", "run.json"}
    arts = {a["name"]: a for a in client.get(f"/v1/jobs/{job['id']}/artifacts").json()["items"]}
    full = client.get(arts["result.bin"]["href"])
    assert full.status_code == 200 and len(full.content) == 5000 == arts["result.bin"]["size"]
    assert hashlib.sha256(full.content).hexdigest() == arts["result.bin"]["sha256"]
    assert arts["result.bin"]["media_type"] == "application/octet-stream"
    part = client.get(arts["result.bin"]["href"], headers={"Range": "bytes=100-199"})
    assert part.status_code == 206 and part.content == full.content[100:200]
    assert part.headers["content-range"] == "bytes 100-199/5000"
    head = client.head(arts["result.bin"]["href"])
    assert head.status_code == 200 and head.content == b""
    assert head.headers["content-length"] == "5000" and head.headers["accept-ranges"] == "bytes"
    for malformed in ("bytes=abc", "bytes=10-5", "items=0-1"):  # RFC 9110: ignored
        ignored = client.get(arts["result.bin"]["href"], headers={"Range": malformed})
        assert ignored.status_code == 200 and ignored.content == full.content, malformed
    beyond = client.get(arts["result.bin"]["href"], headers={"Range": "bytes=9000-"})
    assert beyond.status_code == 416 and beyond.headers["content-range"] == "bytes */5000"
    assert beyond.headers["content-type"].startswith("application/problem+json")
    assert beyond.json()["status"] == 416
    mixed = client.get(arts["result.bin"]["href"], headers={"Range": "bytes=0-1,9000-"})
    assert mixed.status_code == 206 and mixed.content == full.content[:2]  # RFC 9110 §14.2
    assert mixed.headers["content-range"] == "bytes 0-1/5000"
    assert client.get(f"/v1/jobs/{job['id']}/artifacts/..%2Fx").status_code == 404
    etag = full.headers["etag"]  # a client holding the current copy gets 304, no body
    cached = client.get(arts["result.bin"]["href"], headers={"If-None-Match": etag})
    assert cached.status_code == 304 and cached.content == b"" and cached.headers["etag"] == etag
    stale = client.get(arts["result.bin"]["href"], headers={"If-None-Match": '"other"'})
    assert stale.status_code == 200 and stale.content == full.content
    # Delete removes the record and the files.
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404


def test_idempotency_key_returns_the_first_job(shared: Any) -> None:
    client, dataset, _ = shared
    first = submit(
        client, dataset["id"], headers={"Idempotency-Key": "scan-42"}, seconds_per_iteration=0
    )
    again = client.post(
        "/v1/jobs",
        json={
            "dataset_id": dataset["id"],
            "algorithm": "sleep",
            "params": {"seconds_per_iteration": 0},
        },
        headers={"Idempotency-Key": "scan-42"},
    )
    assert again.status_code == 202 and again.json()["id"] == first["id"]
    assert again.headers.get("idempotent-replayed") == "true"
    # the same key for a different request is refused, not answered with the first job
    other = client.post(
        "/v1/jobs",
        json={
            "dataset_id": dataset["id"],
            "algorithm": "sleep",
            "params": {"seconds_per_iteration": 0, "iterations": 7},
        },
        headers={"Idempotency-Key": "scan-42"},
    )
    assert other.status_code == 422, other.text
    assert other.headers["content-type"].startswith("application/problem+json")
    assert other.json()["errors"][0]["field"] == "Idempotency-Key"
    assert first["id"] in other.json()["detail"]
    listed = [j["id"] for j in client.get("/v1/jobs", params={"page_size": 200}).json()["items"]]
    assert listed.count(first["id"]) == 1
    wait_state(client, first["id"], ("succeeded",))


def test_pagination_and_state_filter(shared: Any) -> None:
    client, dataset, _ = shared
    ids = [
        submit(client, dataset["id"], seconds_per_iteration=0, iterations=1)["id"] for _ in range(5)
    ]
    for job_id in ids:
        wait_state(client, job_id, ("succeeded",))
    seen, token = [], None
    while True:
        params: dict[str, Any] = {"page_size": 2, "state": "succeeded"}
        if token:
            params["page_token"] = token
        page = client.get("/v1/jobs", params=params).json()
        seen += [j["id"] for j in page["items"]]
        token = page["next_page_token"]
        if not token:
            break
    assert set(ids) <= set(seen) and len(seen) == len(set(seen))
    all_succeeded = client.get("/v1/jobs", params={"state": "succeeded", "page_size": 200}).json()
    assert len(seen) == len(all_succeeded["items"])
    assert client.get("/v1/jobs", params={"state": "running"}).json()["items"] == []
    # A token continues its own listing only: another filter or resource is a 400.
    first = client.get("/v1/jobs", params={"page_size": 1, "state": "succeeded"}).json()
    token = first["next_page_token"]
    for url, query in (("/v1/jobs", {"state": "failed"}), ("/v1/jobs", {}), ("/v1/datasets", {})):
        answer = client.get(url, params={**query, "page_token": token})
        assert answer.status_code == 400 and "another listing" in answer.json()["detail"]


def test_cancel_running_job_within_two_seconds(shared: Any) -> None:
    client, dataset, _ = shared
    job = submit(client, dataset["id"], iterations=30, seconds_per_iteration=1.0)
    wait_state(client, job["id"], ("running",), timeout=30)
    time.sleep(1.2)  # inside an iteration
    t0 = time.monotonic()
    answer = client.post(f"/v1/jobs/{job['id']}/cancel")
    assert answer.status_code == 202 and answer.json()["state"] in ("cancelling", "cancelled")
    final = wait_state(client, job["id"], ("cancelled", "succeeded", "failed"), timeout=5)
    assert final["state"] == "cancelled"
    assert time.monotonic() - t0 <= 2.0
    assert final["artifacts"] == []


def test_cancel_queued_job_never_runs(shared: Any) -> None:
    client, dataset, _ = shared
    blocker = submit(client, dataset["id"], iterations=3, seconds_per_iteration=0.5)
    queued = submit(client, dataset["id"], iterations=1, seconds_per_iteration=0)
    answer = client.post(f"/v1/jobs/{queued['id']}/cancel").json()
    assert answer["state"] == "cancelled"
    wait_state(client, blocker["id"], ("succeeded",))
    time.sleep(0.3)
    final = client.get(f"/v1/jobs/{queued['id']}").json()
    assert final["state"] == "cancelled" and final["started"] is None and final["attempts"] == 0


def test_failing_job_records_error_and_worker_stays_healthy(shared: Any) -> None:
    client, dataset, _ = shared
    bad = submit(client, dataset["id"], algorithm="fail", message="boom at iteration 3")
    failed = wait_state(client, bad["id"], ("failed", "succeeded"))
    assert failed["state"] == "failed"
    assert failed["error"] == {"type": "ValueError", "message": "boom at iteration 3"}
    good = submit(client, dataset["id"], iterations=1, seconds_per_iteration=0)
    assert wait_state(client, good["id"], ("succeeded", "failed"))["state"] == "succeeded"


def test_sse_events_resume_with_last_event_id(shared: Any) -> None:
    client, dataset, _ = shared
    job = submit(client, dataset["id"], iterations=3, seconds_per_iteration=0.05)
    text = client.get(f"/v1/jobs/{job['id']}/events").text
    events = [block for block in text.split("\n\n") if block.startswith("id: ")]
    ids = [int(e.split("\n")[0][4:]) for e in events]
    assert "event: state" in events[0] and '"succeeded"' in events[-1]
    assert sum("event: progress" in e for e in events) == 3
    resumed = client.get(
        f"/v1/jobs/{job['id']}/events", headers={"Last-Event-ID": str(ids[1])}
    ).text
    resumed_ids = [int(b.split("\n")[0][4:]) for b in resumed.split("\n\n") if b.startswith("id: ")]
    assert resumed_ids == ids[2:]
    for bad in ("garbage", str(2**63), "-1"):  # 2^63 overflowed SQLite mid-stream
        r = client.get(f"/v1/jobs/{job['id']}/events", headers={"Last-Event-ID": bad})
        assert r.status_code == 400 and r.headers["content-type"].startswith(
            "application/problem+json"
        ), (bad, r.status_code)


def test_sse_on_a_queued_job_that_is_deleted_ends_with_a_deleted_event(shared: Any) -> None:
    import threading

    client, dataset, _ = shared
    blocker = submit(client, dataset["id"], iterations=40, seconds_per_iteration=0.05)
    queued = submit(client, dataset["id"], iterations=1, seconds_per_iteration=0)
    received: list[str] = []
    listener = threading.Thread(
        target=lambda: received.append(client.get(f"/v1/jobs/{queued['id']}/events").text)
    )
    listener.start()
    time.sleep(0.3)
    assert client.delete(f"/v1/jobs/{queued['id']}").status_code == 204
    listener.join(timeout=10)
    assert received and received[0].rstrip().endswith(f'data: {{"job_id": "{queued["id"]}"}}')
    assert "event: deleted" in received[0]
    client.post(f"/v1/jobs/{blocker['id']}/cancel")
    wait_state(client, blocker["id"], ("cancelled", "succeeded"))


@pytest.mark.slow
def test_killed_local_worker_process_is_recovered(shared: Any) -> None:
    client, dataset, settings = shared
    job = submit(client, dataset["id"], iterations=4, seconds_per_iteration=0.5)
    wait_state(client, job["id"], ("running",), timeout=30)
    run_json = None
    # The pid of the pool process that holds the job: the lease owner is host:pid:thread.
    from workers.store import Store

    owner = Store(settings.store_url).get_job(job["id"]).lease_owner  # type: ignore[union-attr]
    assert owner is not None, "a running job holds a lease"
    pid = int(owner.split(":")[1])
    os.kill(pid, signal.SIGKILL)
    final = wait_state(client, job["id"], ("succeeded", "failed"), timeout=60)
    assert final["state"] == "succeeded" and final["attempts"] == 2 and final["runs"] == 1
    run_json = client.get(f"/v1/jobs/{job['id']}/artifacts/run.json").json()
    assert run_json["pid"] != pid


def test_metrics_count_jobs(shared: Any) -> None:
    client, dataset, _ = shared

    def succeeded() -> int:
        text = client.get("/metrics").text
        line = next(x for x in text.splitlines() if x.startswith('tomoseg_jobs{state="succeeded"}'))
        return int(line.split()[-1])

    before = succeeded()
    job = submit(client, dataset["id"], iterations=1, seconds_per_iteration=0)
    wait_state(client, job["id"], ("succeeded",))
    assert succeeded() == before + 1
    assert "tomoseg_job_duration_seconds_count" in client.get("/metrics").text
    assert 'tomoseg_queue_depth{queue="local"}' in client.get("/metrics").text
    assert client.get("/readyz").json()["checks"] == {"database": "ok", "broker": "ok"}


@pytest.mark.slow
def test_restart_keeps_records_and_requeues(settings: Settings, tmp_path: Path) -> None:
    from service.main import create_app

    path = write_dx(tmp_path / "a.h5")
    with TestClient(create_app(settings)) as client:
        with open(path, "rb") as fh:
            ds = client.post("/v1/datasets", files={"file": ("a.h5", fh)}).json()
        done = submit(client, ds["id"], iterations=1, seconds_per_iteration=0)
        wait_state(client, done["id"], ("succeeded",))
        long = submit(client, ds["id"], iterations=3, seconds_per_iteration=0.5)
        wait_state(client, long["id"], ("running",), timeout=30)
    # The server stopped mid-job; the next start queues the job again and finishes it.
    with TestClient(create_app(settings)) as client:
        assert client.get(f"/v1/datasets/{ds['id']}").json()["sha256"] == ds["sha256"]
        assert client.get(f"/v1/jobs/{done['id']}").json()["state"] == "succeeded"
        assert (
            wait_state(client, long["id"], ("succeeded", "failed"), timeout=60)["state"]
            == "succeeded"
        )


def test_graceful_restarts_do_not_use_up_the_attempts(settings: Settings, tmp_path: Path) -> None:
    """Stopping the server requeues its job without counting a lost run: more restarts than
    max_attempts used to fail a healthy job as "the worker died 3 times"."""
    from service.main import create_app

    two = settings.model_copy(update={"max_attempts": 2})
    path = write_dx(tmp_path / "a.h5")
    with TestClient(create_app(two)) as client:
        with open(path, "rb") as fh:
            ds = client.post("/v1/datasets", files={"file": ("a.h5", fh)}).json()
        job = submit(client, ds["id"], iterations=40, seconds_per_iteration=0.1)
        wait_state(client, job["id"], ("running",), timeout=30)
    for _ in range(2):  # each start resumes the job, each stop requeues it
        with TestClient(create_app(two)) as client:
            wait_state(client, job["id"], ("running",), timeout=30)
    with TestClient(create_app(two)) as client:
        final = wait_state(client, job["id"], ("succeeded", "failed"), timeout=60)
        assert final["state"] == "succeeded", final.get("error")


def test_queue_routing_by_device_and_request(shared: Any) -> None:
    client, dataset, _ = shared
    cuda = submit(client, dataset["id"], device="cuda", iterations=1, seconds_per_iteration=0)
    assert cuda["queue"] == "gpu"
    cpu = submit(client, dataset["id"], iterations=1, seconds_per_iteration=0)
    assert cpu["queue"] == "cpu"
    params = {"seconds_per_iteration": 0, "iterations": 1}
    forced = submit_job(client, dataset["id"], "sleep", params, queue="gpu")
    assert forced["queue"] == "gpu"
    # DALM runs on the CPU whatever device says: it must not wait for a GPU worker
    dalm = submit_job(client, dataset["id"], "dalm", {"device": "cuda", "iterations": 1})
    assert dalm["queue"] == "cpu"
    client.post(f"/v1/jobs/{dalm['id']}/cancel")
    hook = client.post(
        "/v1/jobs",
        json={
            "dataset_id": dataset["id"],
            "algorithm": "sleep",
            "webhook_url": "http://127.0.0.1:9/x",
        },
    )
    assert hook.status_code == 422 and "WEBHOOK_SECRET" in hook.json()["detail"]
    for job in (cuda, cpu, forced):
        wait_state(client, job["id"], ("succeeded", "failed"))
    wait_state(client, dalm["id"], ("succeeded", "failed", "cancelled"), timeout=60)


def test_geometry_given_with_the_dataset_reaches_its_jobs(shared: Any, tmp_path: Path) -> None:
    """A geometry uploaded with a dataset is what its jobs use (unless the job overrides it)."""
    import json

    import h5py
    import numpy as np

    client, _, _ = shared
    geometry = geometry_2d(angles=8, det=16) | {"volume": {"shape": [10, 12], "voxel_size": 1.5}}
    npy = tmp_path / "sino.npy"
    np.save(npy, np.random.default_rng(1).random((8, 16), dtype=np.float32))
    with open(npy, "rb") as fh:
        response = client.post(
            "/v1/datasets",
            files={"file": ("sino.npy", fh)},
            data={"geometry": json.dumps(geometry)},
        )
    assert response.status_code == 201, response.text
    dataset = response.json()
    job = submit_job(client, dataset["id"], "fbp")
    done = wait_state(client, job["id"], ("succeeded", "failed"), timeout=60)
    assert done["state"] == "succeeded", done.get("error")
    path = tmp_path / "volume.h5"
    path.write_bytes(client.get(f"/v1/jobs/{job['id']}/artifacts/volume.h5").content)
    with h5py.File(path) as fh:
        assert fh["volume"].shape == (10, 12)
        np.testing.assert_allclose(fh.attrs["voxel_size"], [1.5, 1.5])
    # The job's own geometry still wins over the dataset's.
    override = geometry | {"volume": {"shape": [6, 6], "voxel_size": 2.0}}
    job = submit_job(client, dataset["id"], "fbp", geometry=override)
    done = wait_state(client, job["id"], ("succeeded", "failed"), timeout=60)
    assert done["state"] == "succeeded", done.get("error")
    path.write_bytes(client.get(f"/v1/jobs/{job['id']}/artifacts/volume.h5").content)
    with h5py.File(path) as fh:
        assert fh["volume"].shape == (6, 6)


def test_dataset_in_use_cannot_be_deleted(shared: Any, tmp_path: Path) -> None:
    client, _, _ = shared
    with open(write_dx(tmp_path / "busy.h5"), "rb") as fh:
        ds = client.post("/v1/datasets", files={"file": ("busy.h5", fh)}).json()
    job = submit(client, ds["id"], iterations=40, seconds_per_iteration=0.1)
    response = client.delete(f"/v1/datasets/{ds['id']}")
    assert response.status_code == 409 and "cancel them first" in response.json()["detail"]
    assert client.get(f"/v1/datasets/{ds['id']}").status_code == 200
    client.post(f"/v1/jobs/{job['id']}/cancel")
    wait_state(client, job["id"], ("cancelled",), timeout=30)
    assert client.delete(f"/v1/datasets/{ds['id']}").status_code == 204


def test_store_races_on_sqlite(tmp_path: Path) -> None:
    from store_races import (
        check_a_dataset_delete_and_a_submission_never_both_win,
        check_active_limit_holds_under_concurrent_submissions,
        check_cancel_of_a_queued_job_never_races_its_claim,
    )

    from workers.store import Store

    store = Store(f"sqlite:///{tmp_path / 'races.db'}")
    check_active_limit_holds_under_concurrent_submissions(store)
    check_cancel_of_a_queued_job_never_races_its_claim(store)
    check_a_dataset_delete_and_a_submission_never_both_win(store)
