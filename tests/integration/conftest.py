"""Real components: PostgreSQL, Redis, uvicorn and Celery worker processes (fail, not skip, under CI)."""

from __future__ import annotations

import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

# importlib mode: make the helper modules importable by name.
sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "service"))

from integ_helpers import PG_BASE, REDIS_URL, need_server  # noqa: E402


@pytest.fixture(scope="module")
def pg_url() -> Iterator[str]:
    """A fresh schema in the ``test`` database, dropped afterwards."""
    need_server("PostgreSQL", 5432)
    import sqlalchemy as sa

    schema = f"t_{uuid.uuid4().hex[:12]}"
    base = None
    for user in ("postgres", "root"):
        candidate = PG_BASE.format(user=user)
        try:
            engine = sa.create_engine(candidate)
            with engine.begin() as conn:
                conn.execute(sa.text(f"CREATE SCHEMA {schema}"))
            base = candidate
            break
        except sa.exc.OperationalError:
            continue
    if base is None:
        pytest.fail("cannot connect to PostgreSQL as postgres or root")
    yield f"{base}?options=-csearch_path%3D{schema}"
    from workers.store import dispose_engines

    dispose_engines()
    with sa.create_engine(base).begin() as conn:
        conn.execute(sa.text(f"DROP SCHEMA {schema} CASCADE"))


@pytest.fixture(scope="module")
def redis_url() -> str:
    need_server("Redis", 6379)
    import redis

    redis.Redis.from_url(REDIS_URL).flushdb()
    return REDIS_URL
