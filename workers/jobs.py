"""The job contract: what travels to a worker (JSON only, never pickle) and what comes back."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict

JobState = Literal["queued", "running", "succeeded", "failed", "cancelling", "cancelled"]
Outcome = Literal["succeeded", "failed", "cancelled", "duplicate", "leased", "exhausted", "missing"]


class JobMessage(BaseModel):
    """The task message: the job's id is enough, everything else is read from the store."""

    model_config = ConfigDict(extra="forbid")
    job_id: str


class JobOutcome(BaseModel):
    """What one delivery of a job did (the task's JSON return value)."""

    job_id: str
    outcome: Outcome
    lease_remaining_s: float = 0.0
    error: dict[str, Any] | None = None


def error_record(exc: BaseException) -> dict[str, Any]:
    """A JSON-safe error: the exception type and its message (no traceback objects)."""
    return {"type": type(exc).__name__, "message": str(exc)[:2000]}
