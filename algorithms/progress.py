"""Progress and cancellation: the one callback shape every iterative algorithm calls."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass
class IterationState:
    """What an algorithm reports after each iteration.

    ``metrics`` holds the figures the method tracks (``residual``, ``objective``, ...), JSON-safe
    floats only; ``estimate`` is a zero-argument function returning the current estimate (so it is
    only materialised when the callback asks for it).
    """

    iteration: int  # 1-based
    iterations: int  # the planned maximum
    metrics: dict[str, float] = field(default_factory=dict)
    estimate: Callable[[], Any] | None = None
    stage: str = ""


# The callback returns True to ask the algorithm to stop early (it then returns what it has);
# raising (e.g. a cancellation exception from the worker) propagates out of the algorithm untouched.
Callback = Callable[[IterationState], bool | None]


def notify(callback: Callback | None, state: IterationState) -> bool:
    """Call ``callback`` if there is one; True when it asked to stop."""
    if callback is None:
        return False
    return bool(callback(state))
