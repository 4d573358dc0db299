"""The Celery configuration that makes redelivery safe (no broker needed to check it)."""

from __future__ import annotations

import pytest

from workers.celery_app import TASK_NAME, celery_config, make_celery
from workers.settings import Settings


def test_celery_is_json_only_late_ack_one_at_a_time() -> None:
    settings = Settings(
        broker_url="redis://127.0.0.1:6379/15",
        hard_time_limit_s=100,
        soft_time_limit_s=90,
        _env_file=None,
    )  # type: ignore[call-arg]
    conf = celery_config(settings)
    assert conf["task_serializer"] == conf["result_serializer"] == "json"
    assert conf["accept_content"] == ["json"] and "pickle" not in conf["result_accept_content"]
    assert conf["task_acks_late"] and conf["task_reject_on_worker_lost"]
    assert conf["worker_prefetch_multiplier"] == 1
    assert (conf["task_soft_time_limit"], conf["task_time_limit"]) == (90, 100)
    for key in ("broker_transport_options", "result_backend_transport_options"):
        assert conf[key]["visibility_timeout"] > conf["task_time_limit"]
    assert {q.name for q in conf["task_queues"]} == {"cpu", "gpu"}
    app = make_celery(settings)
    assert TASK_NAME in app.tasks


def test_celery_needs_a_broker() -> None:
    with pytest.raises(ValueError, match="BROKER_URL"):
        make_celery(Settings(broker_url=None, _env_file=None))  # type: ignore[call-arg]
