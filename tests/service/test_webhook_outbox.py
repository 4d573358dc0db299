"""The webhook outbox: written with the final state, resent when its sender died, retried, bounded."""

from __future__ import annotations

import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import Any

import pytest

from workers.settings import Settings
from workers.store import JobRow, Store
from workers.webhooks import deliver_pending, verify

SECRET = "whsec_MDEyMzQ1Njc4OWFiY2RlZjAxMjM0NTY3ODlhYmNkZWY="


class _Hook(BaseHTTPRequestHandler):
    received: list[dict[str, str]] = []
    status = 204

    def do_POST(self) -> None:  # noqa: N802 - http.server's naming
        body = self.rfile.read(int(self.headers["content-length"]))
        headers = {k.lower(): v for k, v in self.headers.items()}
        assert verify(SECRET, headers, body)
        _Hook.received.append(headers)
        self.send_response(_Hook.status)
        self.end_headers()

    def log_message(self, *_: Any) -> None:
        pass


@pytest.fixture
def hook_url() -> Any:
    _Hook.received, _Hook.status = [], 204
    server = HTTPServer(("127.0.0.1", 0), _Hook)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_port}/hook"
    server.shutdown()


def _add_job(store: Store, job_id: str, state: str, url: str) -> str:
    store.add_job(
        JobRow(
            id=job_id,
            owner="u",
            state=state,
            algorithm="sleep",
            algorithm_version="1",
            params={},
            webhook_url=url,
        )
    )
    return job_id


def _finished_job(store: Store, url: str) -> str:
    job_id = _add_job(store, "job_outbox", "running", url)
    assert store.finish(job_id, "succeeded")
    return job_id


def test_delivery_owed_by_a_dead_sender_is_sent_once_its_claim_expires(
    settings: Settings, hook_url: str
) -> None:
    configured = settings.model_copy(update={"webhook_secret": SECRET})
    store = Store(configured.store_url)
    job_id = _finished_job(store, hook_url)
    (owed,) = store.pending_webhooks(job_id)  # queued in the same transaction as the state
    assert store.claim_webhook(owed.id, 0.3)  # a worker takes it, then dies without reporting
    assert deliver_pending(store, configured) == 0 and not _Hook.received
    time.sleep(0.4)
    assert deliver_pending(store, configured) == 1  # the supervisor's pass
    assert [h["webhook-id"] for h in _Hook.received] == [owed.id]
    done = store.get_webhook(owed.id)
    assert done is not None and done.state == "delivered" and done.attempts == 1
    assert deliver_pending(store, configured) == 0  # nothing is sent twice


def test_failing_receiver_is_retried_with_the_same_id_then_given_up(
    settings: Settings, hook_url: str
) -> None:
    _Hook.status = 503
    configured = settings.model_copy(
        update={"webhook_secret": SECRET, "webhook_attempts": 3, "webhook_backoff_s": 0.0}
    )
    store = Store(configured.store_url)
    job_id = _finished_job(store, hook_url)
    for _ in range(5):
        deliver_pending(store, configured)
    (owed,) = {h["webhook-id"] for h in _Hook.received}
    record = store.get_webhook(owed)
    assert len(_Hook.received) == 3 and record is not None
    assert record.state == "failed" and record.last_error == "HTTP 503"
    assert store.pending_webhooks(job_id, due_only=False) == []


def test_cancel_before_start_queues_a_webhook(settings: Settings, hook_url: str) -> None:
    store = Store(settings.store_url)
    _add_job(store, "job_c", "queued", hook_url)
    store.request_cancel("job_c")
    assert len(store.pending_webhooks("job_c")) == 1
