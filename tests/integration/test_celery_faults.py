"""Celery over real Redis with PostgreSQL: run, worker SIGKILL, API restart, Redis restart, failure, cancel."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from integ_helpers import (
    REPO,
    Proc,
    free_port,
    service_env,
    start_api,
    start_worker,
    wait_job,
    wait_ready,
)
from svc_helpers import write_dx

pytestmark = [pytest.mark.integration, pytest.mark.slow]


class Deployment:
    """An API process and two Celery workers sharing one storage root and one PostgreSQL schema."""

    def __init__(self, root: Path, pg_url: str, redis_url: str) -> None:
        self.root, self.port = root, free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.env = service_env(root / "data", pg_url, redis_url)
        self.pg_url = pg_url
        self.api: Proc | None = None
        self.workers: dict[str, Proc] = {}

    def start_api(self) -> None:
        self.api = start_api(self.env, self.port, self.root / "api.log")

    def start_worker(self, name: str) -> Proc:
        self.workers[name] = start_worker(self.env, name, self.root / f"{name}.log")
        return self.workers[name]

    def wait_workers(self, count: int, timeout: float = 60.0) -> None:
        from workers.celery_app import make_celery
        from workers.settings import Settings

        app = make_celery(Settings(broker_url=self.env["TOMOSEG_BROKER_URL"], _env_file=None))  # type: ignore[call-arg]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                replies = app.control.ping(timeout=1.0) or []
            except Exception:  # a connection pooled before a Redis restart: try again
                app = make_celery(
                    Settings(broker_url=self.env["TOMOSEG_BROKER_URL"], _env_file=None)
                )  # type: ignore[call-arg]
                replies = []
            if len(replies) >= count:
                return
            time.sleep(0.5)
        raise TimeoutError(f"fewer than {count} Celery workers answered")

    def stop(self) -> None:
        for proc in self.workers.values():
            proc.kill_group(signal.SIGKILL)
        if self.api is not None:
            self.api.stop()

    def submit(self, dataset_id: str, algorithm: str = "sleep", **params: Any) -> dict[str, Any]:
        response = httpx.post(
            f"{self.base}/v1/jobs",
            json={"dataset_id": dataset_id, "algorithm": algorithm, "params": params},
            timeout=10,
        )
        assert response.status_code == 202, response.text
        return response.json()

    def row(self, job_id: str) -> Any:
        from workers.store import Store

        return Store(self.pg_url).get_job(job_id)


@pytest.fixture(scope="module")
def deployment(
    tmp_path_factory: pytest.TempPathFactory, pg_url: str, redis_url: str
) -> Iterator[Deployment]:
    dep = Deployment(tmp_path_factory.mktemp("celery"), pg_url, redis_url)
    try:
        dep.start_api()
        dep.start_worker("w1")
        dep.start_worker("w2")
        dep.wait_workers(2)
        yield dep
    finally:
        dep.stop()


@pytest.fixture(scope="module")
def dataset_id(deployment: Deployment) -> str:
    path = write_dx(deployment.root / "scan.h5")
    with open(path, "rb") as fh:
        response = httpx.post(
            f"{deployment.base}/v1/datasets", files={"file": ("scan.h5", fh)}, timeout=30
        )
    assert response.status_code == 201, response.text
    return response.json()["id"]


def test_celery_job_succeeds(deployment: Deployment, dataset_id: str) -> None:
    job = deployment.submit(dataset_id, iterations=2, seconds_per_iteration=0.1)
    done = wait_job(deployment.base, job["id"], ("succeeded", "failed"))
    assert done["state"] == "succeeded", done
    assert {a["name"] for a in done["artifacts"]} == {"result.bin", "run.json"}
    assert deployment.row(job["id"]).runs == 1


def test_sigkill_worker_mid_job_runs_exactly_once_elsewhere(
    deployment: Deployment, dataset_id: str
) -> None:
    job = deployment.submit(
        dataset_id, iterations=6, seconds_per_iteration=0.5, output_bytes=1 << 20
    )
    wait_job(deployment.base, job["id"], ("running",), timeout=30)
    time.sleep(0.7)
    owner = deployment.row(job["id"]).lease_owner
    child_pid = int(owner.split(":")[1])
    victim = next(name for name, p in deployment.workers.items() if _is_child(child_pid, p.pid))
    deployment.workers[victim].kill_group(signal.SIGKILL)  # the worker node and its pool process
    # While nobody runs it, no partial artifact is visible.
    assert httpx.get(f"{deployment.base}/v1/jobs/{job['id']}/artifacts").json()["items"] == []
    done = wait_job(deployment.base, job["id"], ("succeeded", "failed"), timeout=60)
    assert done["state"] == "succeeded", done
    row = deployment.row(job["id"])
    assert row.runs == 1 and row.attempts == 2
    run = httpx.get(f"{deployment.base}/v1/jobs/{job['id']}/artifacts/run.json").json()
    assert run["pid"] != child_pid
    arts = {
        a["name"]: a
        for a in httpx.get(f"{deployment.base}/v1/jobs/{job['id']}/artifacts").json()["items"]
    }
    assert arts["result.bin"]["size"] == 1 << 20
    deployment.start_worker(victim)
    deployment.wait_workers(2)


def _is_child(pid: int, parent: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().split()
        return int(stat[3]) == parent or pid == parent
    except OSError:
        return False


def test_failing_job_then_worker_still_healthy(deployment: Deployment, dataset_id: str) -> None:
    bad = deployment.submit(dataset_id, algorithm="fail", message="bad pixel map")
    failed = wait_job(deployment.base, bad["id"], ("failed", "succeeded"))
    assert failed["state"] == "failed" and failed["error"]["message"] == "bad pixel map"
    good = deployment.submit(dataset_id, iterations=1, seconds_per_iteration=0)
    assert wait_job(deployment.base, good["id"], ("succeeded", "failed"))["state"] == "succeeded"


def test_cancel_running_and_queued_on_celery(deployment: Deployment, dataset_id: str) -> None:
    running = [
        deployment.submit(dataset_id, iterations=20, seconds_per_iteration=1.0) for _ in range(2)
    ]
    for job in running:
        wait_job(deployment.base, job["id"], ("running",), timeout=30)
    queued = deployment.submit(dataset_id, iterations=1, seconds_per_iteration=0)
    assert (
        httpx.post(f"{deployment.base}/v1/jobs/{queued['id']}/cancel").json()["state"]
        == "cancelled"
    )
    time.sleep(1.1)
    t0 = time.monotonic()
    for job in running:
        httpx.post(f"{deployment.base}/v1/jobs/{job['id']}/cancel")
    for job in running:
        assert (
            wait_job(deployment.base, job["id"], ("cancelled", "failed", "succeeded"), timeout=10)[
                "state"
            ]
            == "cancelled"
        )
    assert time.monotonic() - t0 <= 2.5
    time.sleep(0.5)
    row = deployment.row(queued["id"])
    assert row.state == "cancelled" and row.attempts == 0


def test_restart_api_keeps_every_record(deployment: Deployment, dataset_id: str) -> None:
    before = httpx.get(f"{deployment.base}/v1/jobs", params={"page_size": 200}).json()["items"]
    assert before
    assert deployment.api is not None
    deployment.api.stop()
    deployment.start_api()
    after = httpx.get(f"{deployment.base}/v1/jobs", params={"page_size": 200}).json()["items"]
    strip = lambda jobs: sorted((j["id"], j["state"], j["finished"]) for j in jobs)  # noqa: E731
    assert strip(after) == strip(before)
    assert httpx.get(f"{deployment.base}/v1/datasets/{dataset_id}").status_code == 200


def test_restart_redis_resumes_queued_work(deployment: Deployment, dataset_id: str) -> None:
    busy = [
        deployment.submit(dataset_id, iterations=3, seconds_per_iteration=1.0) for _ in range(2)
    ]
    for job in busy:
        wait_job(deployment.base, job["id"], ("running",), timeout=30)
    queued = [
        deployment.submit(dataset_id, iterations=1, seconds_per_iteration=0) for _ in range(2)
    ]
    # Redis runs without persistence: a restart loses the queued messages.
    subprocess.run(
        ["redis-cli", "-p", "6379", "shutdown", "nosave"], capture_output=True, timeout=10
    )
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            if httpx.get(f"{deployment.base}/readyz").status_code == 503:
                break
            time.sleep(0.1)
        assert httpx.get(f"{deployment.base}/readyz").status_code == 503
    finally:
        subprocess.run(["bash", "scripts/services.sh"], cwd=REPO, capture_output=True, timeout=60)
    wait_ready(deployment.base, timeout=30)
    deadline = time.monotonic() + 30
    while "broker restarted" not in (deployment.root / "api.log").read_text():
        assert time.monotonic() < deadline, "the supervisor never noticed the Redis restart"
        time.sleep(0.2)
    for job in busy + queued:
        done = wait_job(
            deployment.base, job["id"], ("succeeded", "failed", "cancelled"), timeout=90
        )
        assert done["state"] == "succeeded", done
    deployment.wait_workers(2)
    after = deployment.submit(dataset_id, iterations=1, seconds_per_iteration=0)
    assert (
        wait_job(deployment.base, after["id"], ("succeeded", "failed"), timeout=60)["state"]
        == "succeeded"
    )
    assert os.environ.get("CI") is None or httpx.get(f"{deployment.base}/readyz").status_code == 200
