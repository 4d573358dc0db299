"""Webhooks on a job's final state, signed per Standard Webhooks (HMAC-SHA256 over id.timestamp.body)."""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import logging
import threading
import time
import uuid
from typing import Any

from workers.settings import Settings
from workers.store import JobRow, as_utc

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


def deliver(url: str, body: dict[str, Any], settings: Settings) -> bool:
    """POST with retries and exponential backoff; True once a 2xx came back."""
    import httpx

    raw = json.dumps(body, separators=(",", ":")).encode()
    msg_id = f"msg_{uuid.uuid4().hex}"
    for attempt in range(settings.webhook_attempts):
        ts = int(time.time())
        headers = {
            "content-type": "application/json",
            "webhook-id": msg_id,
            "webhook-timestamp": str(ts),
            "webhook-signature": sign(settings.webhook_secret or "", msg_id, ts, raw),
        }
        try:
            response = httpx.post(url, content=raw, headers=headers, timeout=10.0)
            if 200 <= response.status_code < 300:
                return True
            log.warning("webhook %s answered %s", url, response.status_code)
        except httpx.HTTPError as exc:
            log.warning("webhook %s failed: %s", url, exc)
        time.sleep(settings.webhook_backoff_s * (2**attempt))
    return False


def deliver_in_background(row: JobRow, settings: Settings) -> threading.Thread | None:
    if not row.webhook_url or not settings.webhook_secret:
        return None
    thread = threading.Thread(
        target=deliver, args=(row.webhook_url, payload(row), settings), daemon=True
    )
    thread.start()
    return thread
