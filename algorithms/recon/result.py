"""The result every iterative reconstruction returns, and the per-iteration reporting they share."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from algorithms.progress import Callback, IterationState, notify


@dataclass
class ReconResult:
    """``image``: the estimate (float32 tensor, the operator's domain shape); ``convergence``: one
    JSON-safe dict per iteration (``iteration`` plus the metrics the method tracks)."""

    image: torch.Tensor
    convergence: list[dict[str, Any]] = field(default_factory=list)
    stopped_early: bool = False

    @property
    def iterations(self) -> int:
        return len(self.convergence)


def _json_safe(value: float) -> float | None:
    """JSON has no inf/NaN: record them as null."""
    value = float(value)
    return value if math.isfinite(value) else None


class IterationReporter:
    """Records one convergence dict per iteration and asks the callback whether to stop."""

    def __init__(self, callback: Callback | None, iterations: int, stage: str = "") -> None:
        self.callback, self.iterations, self.stage = callback, int(iterations), stage
        self.records: list[dict[str, Any]] = []

    def report(
        self, iteration: int, metrics: dict[str, float], estimate: Callable[[], Any]
    ) -> bool:
        """Record ``metrics`` for 1-based ``iteration``; True when the callback asks to stop."""
        clean = {k: _json_safe(v) for k, v in metrics.items()}
        self.records.append({"iteration": int(iteration), **clean})
        state = IterationState(
            iteration=int(iteration),
            iterations=self.iterations,
            metrics={k: float(v) for k, v in metrics.items()},
            estimate=estimate,
            stage=self.stage,
        )
        return notify(self.callback, state)


def norm(t: torch.Tensor) -> float:
    """Euclidean norm of a whole tensor as a Python float."""
    return float(torch.linalg.vector_norm(t))
