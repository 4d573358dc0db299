"""What a pipeline gets: where the data is, where outputs go, and how to report progress or see a cancel."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from algorithms.io._atomic import atomic_write_path as atomic_path
from algorithms.progress import Callback, IterationState


class JobCancelled(Exception):
    """Raised by the progress function when the job was asked to cancel."""


class ProgressFn(Protocol):
    def __call__(
        self,
        *,
        stage: str,
        fraction: float,
        iteration: int | None = None,
        iterations: int | None = None,
        message: str = "",
    ) -> None:
        """Record progress; raises JobCancelled when the job should stop."""


def no_progress(**_: Any) -> None:
    """A progress function that records nothing and never cancels."""


@dataclass
class JobContext:
    """Inputs and sinks of one pipeline run.

    ``geometry`` is geometry JSON overriding the one stored in the dataset file (or None).
    ``resolve_reference`` turns a reference parameter (e.g. a calibration id in the service, a
    file path on the command line) into a local file path.
    ``rows`` restricts a parallel3d job to a slab of detector rows (scale-out); None = all.
    """

    dataset_path: Path
    outdir: Path
    geometry: dict[str, Any] | None = None
    progress: ProgressFn = no_progress
    resolve_reference: Callable[[str], Path] = Path
    rows: tuple[int, int] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def artifact(self, name: str) -> Path:
        """Final path of artifact ``name`` in the output folder."""
        self.outdir.mkdir(parents=True, exist_ok=True)
        return self.outdir / name

    def callback(self, stage: str, lo: float = 0.0, hi: float = 1.0, every: int = 1) -> Callback:
        """An algorithm callback mapping iteration i/n to job fraction lo + (hi - lo) * i/n."""

        def _cb(state: IterationState) -> bool:
            if state.iteration % every == 0 or state.iteration == state.iterations:
                frac = lo + (hi - lo) * min(1.0, state.iteration / max(1, state.iterations))
                # the data misfit relative to the data where the method tracks it (same meaning
                # across algorithms), else the method's own residual
                relative = state.metrics.get("relative_residual")
                residual = state.metrics.get("residual")
                if relative is not None:
                    msg = f"relative residual {relative:.4g}"
                elif residual is not None:
                    msg = f"residual {residual:.4g}"
                else:
                    msg = ""
                self.progress(
                    stage=stage or state.stage,
                    fraction=frac,
                    iteration=state.iteration,
                    iterations=state.iterations,
                    message=msg,
                )
            return False

        return _cb


__all__ = ["JobCancelled", "JobContext", "ProgressFn", "atomic_path", "no_progress"]
