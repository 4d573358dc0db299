"""The Celery application: JSON only, late acks, one task at a time, bounded redelivery, two queues."""

from __future__ import annotations

from typing import Any

from celery import Celery
from celery.signals import worker_process_init
from kombu import Queue

from workers.settings import Settings
from workers.store import dispose_engines

TASK_NAME = "tomoseg.run_job"
_SETTINGS: dict[str, Settings] = {}


def celery_config(settings: Settings) -> dict[str, Any]:
    """The configuration that makes at-least-once delivery safe (the lease makes it exactly-once)."""
    transport = {"visibility_timeout": settings.visibility_timeout_s}
    return {
        "task_serializer": "json",
        "result_serializer": "json",
        "accept_content": ["json"],
        "result_accept_content": ["json"],
        "task_acks_late": True,
        "worker_prefetch_multiplier": 1,
        "task_reject_on_worker_lost": True,
        "task_soft_time_limit": settings.soft_time_limit_s,
        "task_time_limit": settings.hard_time_limit_s,
        "broker_transport_options": transport,
        "result_backend_transport_options": transport,
        "task_queues": (Queue("cpu"), Queue("gpu")),
        "task_default_queue": "cpu",
        "broker_connection_retry_on_startup": True,
        "broker_connection_max_retries": None,
        "worker_cancel_long_running_tasks_on_connection_loss": False,
        "worker_hijack_root_logger": False,
        "result_expires": 24 * 3600,
        "broker_heartbeat": 10,
        "redis_socket_keepalive": True,
        "redis_retry_on_timeout": True,
    }


def make_celery(settings: Settings) -> Celery:
    """A Celery app bound to ``settings`` (its broker, limits and job store)."""
    if not settings.broker_url:
        raise ValueError("the Celery executor needs TOMOSEG_BROKER_URL (redis://...)")
    app = Celery("tomoseg", broker=settings.broker_url, backend=settings.result_backend or None)
    app.conf.update(celery_config(settings))
    _SETTINGS["current"] = settings

    @app.task(name=TASK_NAME, bind=True, max_retries=None)
    def run_job_task(self: Any, job_id: str) -> dict[str, Any]:
        from workers.tasks import run_job

        current = _SETTINGS["current"]
        outcome = run_job(job_id, current)
        if outcome.outcome == "leased":
            # Another delivery holds a live lease: look again once it would have expired (if its
            # worker died, the lease lapses and this delivery takes over; if not, the job is final).
            raise self.retry(countdown=outcome.lease_remaining_s + 0.5)
        return outcome.model_dump()

    return app


@worker_process_init.connect
def _after_fork(**_: Any) -> None:
    # Pooled database connections must not cross a fork; CUDA is never touched before this point.
    dispose_engines()
