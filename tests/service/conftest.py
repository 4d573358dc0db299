"""Fixtures of the service tests: settings on a temporary data dir, an app with the local executor."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from workers.settings import Settings

sys.path.insert(0, str(Path(__file__).parent))  # importlib mode: make svc_helpers importable

from svc_helpers import write_dx  # noqa: E402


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
