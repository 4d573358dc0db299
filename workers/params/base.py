"""Base class for algorithm parameters and the catalogue entry every algorithm module declares."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from pydantic import ConfigDict, model_validator

from algorithms.json_kinds import NoKindCoercion

InputKind = Literal["projections", "spectral"]
Queue = Literal["cpu", "gpu"]
ALL_GEOMETRIES = ("parallel2d", "fan2d", "parallel3d", "cone3d")


class StrictParams(NoKindCoercion):
    """A parameter object (top level or nested): unknown fields, NaN/Inf and values of another
    JSON kind than declared are rejected (the API answers 422 naming them)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _name_or_alias(cls, data: Any) -> Any:
        """``lambda`` and its synonym ``lam`` both given: say so (pydantic would call one of
        them an unknown field)."""
        if isinstance(data, dict):
            for name, field in cls.model_fields.items():
                if field.alias and field.alias != name and name in data and field.alias in data:
                    raise ValueError(
                        f"give either {field.alias!r} or its synonym {name!r}, not both"
                    )
        return data


class AlgorithmParams(StrictParams):
    """Parameters of one algorithm: unknown fields are rejected (the API answers 422 naming them)."""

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
    # True when the pipeline honours ``JobContext.rows`` (a parallel3d slab of detector rows).
    takes_rows: bool = False
    # The geometry types (contract v1 ``type``) the pipeline accepts; checked before a job runs.
    geometry_types: tuple[str, ...] = ALL_GEOMETRIES
    # False when the pipeline runs on the CPU whatever ``device`` says (DALM): such jobs are not
    # routed to the gpu queue for device=cuda, where a deployment without GPU workers would
    # leave them queued.
    uses_device: bool = True
    # True when the pipeline needs equal in-plane voxel sizes (DALM's mesh rasteriser).
    square_pixels: bool = False

    def mismatch(
        self, kind: str, geometry_type: str, geometry: dict[str, Any] | None = None
    ) -> tuple[str, str] | None:
        """Why data of ``kind`` with a ``geometry_type`` geometry (its JSON when known) cannot
        run: (field, message)."""
        if (self.input_kind == "spectral") != (kind == "spectral"):
            return "dataset_id", f"{self.name} needs {self.input_kind} data, not {kind} data"
        if geometry_type not in self.geometry_types:
            return "geometry", (
                f"{self.name} accepts {', '.join(self.geometry_types)} geometries, "
                f"not {geometry_type}"
            )
        voxel = ((geometry or {}).get("volume") or {}).get("voxel_size")
        if self.square_pixels and isinstance(voxel, list) and len(voxel) >= 2:
            in_plane = [float(v) for v in voxel[-2:]]
            if abs(in_plane[0] - in_plane[1]) > 1e-9 * max(in_plane):
                return "geometry", f"{self.name} needs square pixels, got volume voxel_size {voxel}"
        return None
