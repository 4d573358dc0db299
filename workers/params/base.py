"""Base class for algorithm parameters and the catalogue entry every algorithm module declares."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict

InputKind = Literal["projections", "spectral"]
Queue = Literal["cpu", "gpu"]
ALL_GEOMETRIES = ("parallel2d", "fan2d", "parallel3d", "cone3d")


class AlgorithmParams(BaseModel):
    """Parameters of one algorithm: unknown fields are rejected (the API answers 422 naming them)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    device: Literal["cpu", "cuda"] = "cpu"


@dataclass(frozen=True)
class AlgorithmEntry:
    """One algorithm of the service.

    ``pipeline`` is "module:function", imported lazily by the worker only (never by the API);
    the function has the signature ``run(ctx: JobContext, params) -> dict`` (workers/pipelines/context.py).
    """

    name: str
    version: str
    summary: str
    params: type[AlgorithmParams]
    pipeline: str
    input_kind: InputKind = "projections"
    queue: Queue = "cpu"
    # True when a parallel3d job can be split into slabs of detector rows (FBP, SIRT, CGLS, TV).
    slab_separable: bool = False
    # The geometry types (contract v1 ``type``) the pipeline accepts; checked before a job runs.
    geometry_types: tuple[str, ...] = ALL_GEOMETRIES

    def mismatch(self, kind: str, geometry_type: str) -> tuple[str, str] | None:
        """Why data of ``kind`` with a ``geometry_type`` geometry cannot run: (field, message)."""
        if (self.input_kind == "spectral") != (kind == "spectral"):
            return "dataset_id", f"{self.name} needs {self.input_kind} data, not {kind} data"
        if geometry_type not in self.geometry_types:
            return "geometry", (
                f"{self.name} accepts {', '.join(self.geometry_types)} geometries, "
                f"not {geometry_type}"
            )
        return None
