"""Test-only diagnostic algorithms (``sleep``, ``fail``), listed only when ``TOMOSEG_DIAGNOSTICS`` is on.

They exercise the job lifecycle (progress, cancel, failure, worker death) without any numerics.
"""

from __future__ import annotations

import os
import time
from typing import Annotated, Any

from pydantic import Field

from workers.params.base import AlgorithmEntry, AlgorithmParams
from workers.pipelines.context import JobContext, atomic_path


class SleepParams(AlgorithmParams):
    """Sleep ``seconds_per_iteration`` per iteration, reporting progress each time."""

    iterations: Annotated[int, Field(ge=1, le=10_000)] = 3
    seconds_per_iteration: Annotated[float, Field(ge=0, le=60)] = 1.0
    # Write this many bytes to result.bin (to test that half-written artifacts stay hidden).
    output_bytes: Annotated[int, Field(ge=0, le=1 << 30)] = 1024


class FailParams(AlgorithmParams):
    """Raise ``ValueError(message)`` after one progress report."""

    message: str = "diagnostic failure"


def run_sleep(ctx: JobContext, params: SleepParams) -> dict[str, Any]:
    """Sleep, report progress, then write ``result.bin`` and ``run.json`` atomically."""
    for i in range(1, params.iterations + 1):
        time.sleep(params.seconds_per_iteration)
        ctx.progress(
            stage="sleep",
            fraction=i / params.iterations,
            iteration=i,
            iterations=params.iterations,
        )
    with atomic_path(ctx.artifact("result.bin")) as tmp:
        with open(tmp, "wb") as fh:
            remaining = params.output_bytes
            while remaining > 0:
                n = min(remaining, 1 << 20)
                fh.write(b"\x01" * n)
                remaining -= n
                time.sleep(0)  # a kill here must leave no visible result.bin
    with atomic_path(ctx.artifact("run.json")) as tmp:
        tmp.write_text(f'{{"pid": {os.getpid()}, "rows": {list(ctx.rows or [])}}}')
    return {"iterations": params.iterations, "pid": os.getpid()}


def run_fail(ctx: JobContext, params: FailParams) -> dict[str, Any]:
    ctx.progress(stage="fail", fraction=0.5)
    raise ValueError(params.message)


ENTRIES = [
    AlgorithmEntry(
        name="sleep",
        version="1",
        summary="Diagnostic: sleeps per iteration (lifecycle tests only).",
        params=SleepParams,
        pipeline="workers.diagnostic:run_sleep",
        slab_separable=True,
    ),
    AlgorithmEntry(
        name="fail",
        version="1",
        summary="Diagnostic: always raises (lifecycle tests only).",
        params=FailParams,
        pipeline="workers.diagnostic:run_fail",
    ),
]
