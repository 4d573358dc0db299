"""Fixtures of the service tests: settings on a temporary data dir, an app with the local executor."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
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


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return Settings(
        data_dir=tmp_path / "data",
        diagnostics=True,
        lease_seconds=5.0,
        progress_interval_s=0.0,
        max_upload_bytes=4 * 1024 * 1024,
        max_array_elements=10_000_000,
        allowed_roots=[tmp_path / "shared"],
        local_workers=1,
        _env_file=None,  # type: ignore[call-arg]
    )


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    from service.main import create_app

    with TestClient(create_app(settings)) as test_client:
        yield test_client


@pytest.fixture
def dataset(client: TestClient, tmp_path: Path) -> dict[str, Any]:
    path = write_dx(tmp_path / "scan.h5")
    with open(path, "rb") as fh:
        response = client.post(
            "/v1/datasets", files={"file": ("scan.h5", fh, "application/x-hdf5")}
        )
    assert response.status_code == 201, response.text
    return response.json()
