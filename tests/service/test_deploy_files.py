"""Deployment files: docker-compose.yml is well formed and .env.example documents every setting."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from workers.settings import Settings

REPO = Path(__file__).parents[2]


def test_compose_has_the_services_and_gpu_reservation() -> None:
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"redis", "postgres", "api", "worker-cpu", "worker-gpu"} <= set(services)
    gpu = services["worker-gpu"]
    assert gpu["profiles"] == ["gpu"]
    assert gpu["deploy"]["resources"]["reservations"]["devices"][0]["driver"] == "nvidia"
    for name in ("api", "worker-cpu", "worker-gpu"):
        assert "storage:/data" in services[name]["volumes"]
        assert services[name]["environment"]["TOMOSEG_BROKER_URL"].startswith("redis://")
    assert (
        "--queues" in services["worker-gpu"]["command"]
        and "gpu" in services["worker-gpu"]["command"]
    )


def test_env_example_documents_every_setting() -> None:
    documented = set(
        re.findall(r"^(TOMOSEG_[A-Z0-9_]+)=", (REPO / ".env.example").read_text(), re.M)
    )
    expected = {f"TOMOSEG_{name.upper()}" for name in Settings.model_fields}
    assert expected - documented == set()
