"""Webhooks on a job's final state, signed per Standard Webhooks (HMAC-SHA256 over id.timestamp.body)."""

from __future__ import annotations

import base64
import hashlib
import hmac
import ipaddress
import json
import logging
import socket
import threading
import time
from typing import Any
from urllib.parse import urlsplit

from workers.settings import Settings
from workers.store import JobRow, Store, as_utc

log = logging.getLogger(__name__)


def secret_bytes(secret: str) -> bytes:
    """``whsec_<base64>`` (the scheme's format) or any other string taken as raw bytes."""
    if secret.startswith("whsec_"):
        return base64.b64decode(secret[len("whsec_") :])
    return secret.encode()


def sign(secret: str, msg_id: str, timestamp: int, body: bytes) -> str:
    """The ``webhook-signature`` header value: ``v1,<base64 HMAC-SHA256(id.timestamp.body)>``."""
    signed = f"{msg_id}.{timestamp}.".encode() + body
    digest = hmac.new(secret_bytes(secret), signed, hashlib.sha256).digest()
    return "v1," + base64.b64encode(digest).decode()


def verify(secret: str, headers: dict[str, str], body: bytes, tolerance_s: int = 300) -> bool:
    """Check a delivery as a receiver would (used by the tests and documented for users)."""
    msg_id, ts = headers["webhook-id"], int(headers["webhook-timestamp"])
    if abs(time.time() - ts) > tolerance_s:
        return False
    expected = sign(secret, msg_id, ts, body).split(",", 1)[1]
    given = [
        s.split(",", 1)[1] for s in headers["webhook-signature"].split() if s.startswith("v1,")
    ]
    return any(hmac.compare_digest(expected, g) for g in given)


def payload(row: JobRow) -> dict[str, Any]:
    def iso(value: Any) -> str | None:
        value = as_utc(value)
        return value.isoformat() if value else None

    return {
        "type": f"job.{row.state}",
        "timestamp": iso(row.finished),
        "data": {
            "id": row.id,
            "state": row.state,
            "algorithm": row.algorithm,
            "algorithm_version": row.algorithm_version,
            "created": iso(row.created),
            "finished": iso(row.finished),
            "error": row.error,
            "summary": row.summary,
        },
    }


CLAIM_S = 15.0  # one attempt's hold on a delivery: the 10 s request timeout plus a margin


def forbidden_target(url: str) -> str | None:
    """Why ``url`` must not receive webhooks, or None.

    Link-local (169.254.0.0/16 with the cloud metadata services, fe80::/10), multicast and
    unspecified addresses are never a receiver: refusing them keeps a job's webhook from probing
    the server's own infrastructure. Loopback and private networks stay allowed (a dashboard on
    the beamline network, a receiver beside the server). Checked at submission and again before
    every delivery, on every address the host name resolves to.
    """
    host = urlsplit(url).hostname or ""
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except OSError:
        return None  # unresolvable now: the delivery fails and is retried like any other error
    for info in infos:
        address = ipaddress.ip_address(str(info[4][0]).split("%")[0])
        if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
            address = address.ipv4_mapped  # ::ffff:169.254.169.254 reaches the IPv4 host
        if address.is_link_local or address.is_multicast or address.is_unspecified:
            return f"{host} resolves to {address}, a link-local, multicast or unspecified address"
    return None


def send_once(url: str, msg_id: str, raw: bytes, settings: Settings) -> str | None:
    """One signed POST; None once a 2xx came back, else what went wrong."""
    import httpx

    refused = forbidden_target(url)
    if refused:
        log.warning("webhook %s refused: %s", url, refused)
        return f"refused: {refused}"

    ts = int(time.time())
    headers = {
        "content-type": "application/json",
        "webhook-id": msg_id,
        "webhook-timestamp": str(ts),
        "webhook-signature": sign(settings.webhook_secret or "", msg_id, ts, raw),
    }
    try:
        response = httpx.post(url, content=raw, headers=headers, timeout=10.0)
    except httpx.HTTPError as exc:
        log.warning("webhook %s failed: %s", url, exc)
        return f"{type(exc).__name__}: {exc}"[:500]
    if 200 <= response.status_code < 300:
        return None
    log.warning("webhook %s answered %s", url, response.status_code)
    return f"HTTP {response.status_code}"


def deliver_pending(store: Store, settings: Settings, job_id: str | None = None) -> int:
    """Attempt every delivery that is due (of one job, or all); returns how many were sent."""
    if not settings.webhook_secret:
        return 0
    sent = 0
    for delivery in store.pending_webhooks(job_id):
        if not store.claim_webhook(delivery.id, CLAIM_S):
            continue  # another sender holds it
        job = store.get_job(delivery.job_id)
        if job is None:
            error: str | None = "the job was deleted"
            store.webhook_attempted(
                delivery.id, delivered=False, error=error, max_attempts=1, retry_s=0
            )
            continue
        raw = json.dumps(payload(job), separators=(",", ":")).encode()
        error = send_once(delivery.url, delivery.id, raw, settings)
        store.webhook_attempted(
            delivery.id,
            delivered=error is None,
            error=error,
            max_attempts=settings.webhook_attempts,
            retry_s=settings.webhook_backoff_s * (2 ** (delivery.attempts or 0)),
        )
        sent += error is None
    return sent


def _deliver_job(store: Store, settings: Settings, job_id: str) -> None:
    # Retry on the worker while it lives; the supervisor takes over whatever is left if it dies.
    for attempt in range(settings.webhook_attempts):
        deliver_pending(store, settings, job_id)
        if not store.pending_webhooks(job_id, due_only=False):
            return
        time.sleep(settings.webhook_backoff_s * (2**attempt))


def deliver_in_background(store: Store, row: JobRow, settings: Settings) -> threading.Thread | None:
    """Start delivering the outbox entries of a job that just ended (no-op without a webhook)."""
    if not row.webhook_url or not settings.webhook_secret:
        return None
    thread = threading.Thread(
        target=_deliver_job, args=(store, settings, row.id), daemon=True, name="tomoseg-webhook"
    )
    thread.start()
    return thread
