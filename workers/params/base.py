"""Base class for algorithm parameters and the catalogue entry every algorithm module declares."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict

InputKind = Literal["projections", "spectral"]
Queue = Literal["cpu", "gpu"]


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
