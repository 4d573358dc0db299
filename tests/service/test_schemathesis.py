"""Property-based API fuzzing from the OpenAPI schema: no input makes the service answer 5xx."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck
from hypothesis import settings as hypothesis_settings

from service.main import create_app
from workers.settings import Settings

_ROOT = Path(__import__("tempfile").mkdtemp(prefix="tomoseg-schemathesis-"))
APP = create_app(
    Settings(
        data_dir=_ROOT / "data",
        diagnostics=True,
        allowed_roots=[_ROOT / "shared"],
        max_upload_bytes=1 << 20,
        _env_file=None,  # type: ignore[call-arg]
    )
)
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


@pytest.fixture(scope="module", autouse=True)
def _lifespan() -> Iterator[None]:
    with TestClient(APP):  # the executor and supervisor live as long as the module runs
        yield


@pytest.mark.slow
@schema.parametrize()
@hypothesis_settings(
    max_examples=8, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck)
)
def test_no_input_makes_a_5xx(case: schemathesis.Case) -> None:
    response = case.call()
    assert response.status_code < 500, (
        case.method,
        case.path,
        response.status_code,
        response.text[:500],
    )
    if response.status_code >= 400 and case.method != "HEAD":
        content_type = response.headers.get("content-type") or [""]
        assert content_type[0].startswith("application/problem+json"), (case.method, case.path)
