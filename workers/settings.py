"""Deployment settings shared by the API and the workers (pydantic-settings: env ``TOMOSEG_*`` and ``.env``)."""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

PLACEHOLDER_SECRETS = {"", "changeme", "change-me", "secret", "whsec_changeme"}


class ApiKeySpec(BaseModel):
    """One API key as configured: its SHA-256 (never the key itself) and its scopes."""

    name: str
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    scopes: list[Literal["read", "submit", "admin"]] = ["read", "submit"]


class Settings(BaseSettings):
    """Every setting of a deployment; ``.env.example`` documents each one."""

    model_config = SettingsConfigDict(
        env_prefix="TOMOSEG_", env_file=".env", extra="ignore", env_nested_delimiter="__"
    )

    environment: Literal["development", "production"] = "development"
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    data_dir: Path = Path("data")
    # SQLAlchemy URL of the job store; None = a SQLite file under data_dir.
    database_url: str | None = None
    # Celery broker (redis://...); None = the embedded local executor.
    broker_url: str | None = None
    result_backend: str | None = None
    local_workers: int = Field(default=1, ge=1, le=64)
    # Folders a dataset may be registered from (no copy); empty = registration disabled.
    allowed_roots: list[Path] = []
    api_keys: list[ApiKeySpec] = []
    # Limits: every one bounded and configurable.
    max_upload_bytes: int = Field(default=8 * 1024**3, ge=1)
    # Any other request body (job and registration JSON): read whole, so kept small.
    max_json_bytes: int = Field(default=8 * 1024**2, ge=1024)
    # An upload body that sends nothing for this long is answered 408 and dropped.
    upload_idle_timeout_s: float = Field(default=300.0, gt=0)
    # ... or that averages fewer bytes per second than this once that time has passed.
    upload_min_rate_bytes_s: float = Field(default=1024.0, ge=0)
    max_array_elements: int = Field(default=2 * 1024**3, ge=1)
    max_dimension: int = Field(default=65_536, ge=1)
    max_iterations: int = Field(default=100_000, ge=1)
    max_active_jobs_per_key: int = Field(default=16, ge=1)
    max_page_size: int = Field(default=200, ge=1)
    # Job execution.
    lease_seconds: float = Field(default=30.0, gt=0)
    max_attempts: int = Field(default=3, ge=1)
    soft_time_limit_s: int = Field(default=6 * 3600, ge=1)
    hard_time_limit_s: int = Field(default=6 * 3600 + 120, ge=1)
    progress_interval_s: float = Field(default=0.25, ge=0)
    # Scale-out: rows per slab task for slice-separable parallel3d jobs (0 = never split).
    slab_rows: int = Field(default=0, ge=0)
    # Retention: artifacts of finished jobs are pruned after this many days (0 = keep for ever).
    retention_days: float = Field(default=30.0, ge=0)
    prune_interval_s: float = Field(default=3600.0, gt=0)
    # Webhooks (Standard Webhooks): secret "whsec_<base64>"; None = webhooks unsigned-disabled.
    webhook_secret: str | None = None
    webhook_attempts: int = Field(default=5, ge=1, le=20)
    webhook_backoff_s: float = Field(default=1.0, ge=0)
    # Test-only diagnostic algorithms (sleep, fail); never enable in production.
    diagnostics: bool = False

    @field_validator("api_keys", "allowed_roots", mode="before")
    @classmethod
    def _json_list(cls, value: object) -> object:
        if isinstance(value, str):
            return json.loads(value) if value.strip() else []
        return value

    @cached_property
    def store_url(self) -> str:
        """The job store URL (SQLite under data_dir by default)."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'tomoseg.db').resolve()}"

    @property
    def visibility_timeout_s(self) -> int:
        """Redis redelivers an unacked message after this: kept above the hard time limit."""
        return self.hard_time_limit_s + 600

    def check_deployable(self) -> None:
        """Refuse settings that are unsafe: public bind without keys, placeholder secrets."""
        loopback = self.host in ("127.0.0.1", "localhost", "::1")
        if not loopback and not self.api_keys:
            raise ValueError(
                f"refusing to bind {self.host}: configure TOMOSEG_API_KEYS or bind to 127.0.0.1"
            )
        if self.environment != "development" and self.webhook_secret in PLACEHOLDER_SECRETS:
            raise ValueError("TOMOSEG_WEBHOOK_SECRET is a placeholder; set a real secret")
