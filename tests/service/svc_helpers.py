"""Helpers shared by the service and integration tests (tiny datasets, geometry, polling)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from fastapi.testclient import TestClient

from workers.settings import Settings


def write_dx(
    path: Path, shape: tuple[int, int, int] = (8, 1, 16), seed: int = 0, theta: bool = True
) -> Path:
    """A tiny Data Exchange file of line integrals (angles, rows, cols)."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as fh:
        fh.create_dataset("exchange/data", data=rng.random(shape, dtype=np.float32))
        if theta:
            fh.create_dataset("exchange/theta", data=np.linspace(0, 180, shape[0], endpoint=False))
    return path


def geometry_2d(angles: int = 8, det: int = 16) -> dict[str, Any]:
    return {
        "version": 1,
        "type": "parallel2d",
        "angles_deg": {"start": 0, "stop": 180, "count": angles},
        "detector": {"count": det, "spacing": 1.0},
    }


def wait_state(
    client: TestClient, job_id: str, states: tuple[str, ...], timeout: float = 30.0
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["state"] in states:
            return job
        if time.monotonic() > deadline:
            raise AssertionError(f"job {job_id} still {job['state']} after {timeout} s")
        time.sleep(0.05)


def submit_job(
    client: TestClient,
    dataset_id: str,
    algorithm: str = "sleep",
    params: dict[str, Any] | None = None,
    *,
    headers: dict[str, str] | None = None,
    **fields: Any,
) -> dict[str, Any]:
    """POST /v1/jobs (``fields`` such as ``queue`` or ``webhook_url`` beside the params) and
    return the job record, asserting the 202."""
    body = {"dataset_id": dataset_id, "algorithm": algorithm, "params": params or {}} | fields
    response = client.post("/v1/jobs", json=body, headers=headers or {})
    assert response.status_code == 202, response.text
    return dict(response.json())


def submit_sleep(
    client: TestClient, dataset_id: str, iterations: int = 1, seconds_per_iteration: float = 0.0
) -> dict[str, Any]:
    """Submit the diagnostic ``sleep`` job and return its record (asserting the 202)."""
    params = {"iterations": iterations, "seconds_per_iteration": seconds_per_iteration}
    return submit_job(client, dataset_id, "sleep", params)


def assert_problem(response: Any, status: int, needle: str = "") -> dict[str, Any]:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert body["status"] == status and body["title"] and body["detail"]
    if needle:
        assert needle in json.dumps(body), body
    return body


def assert_nothing_stored(client: TestClient, settings: Settings) -> None:
    assert client.get("/v1/datasets").json()["items"] == []
    leftovers = list((settings.data_dir / "datasets").iterdir())
    assert leftovers == [], leftovers


def upload(
    client: TestClient, path: Path, content_type: str = "application/x-hdf5", geometry: Any = None
) -> Any:
    data = {"geometry": json.dumps(geometry)} if geometry is not None else {}
    with open(path, "rb") as fh:
        return client.post("/v1/datasets", files={"file": (path.name, fh, content_type)}, data=data)
