"""The geometry JSON of the contract (version 1), validated by pydantic and turned into domain objects."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    ConfigDict,
    Discriminator,
    Field,
    PositiveFloat,
    Tag,
    field_validator,
    model_validator,
)

from algorithms.geometry import Cone3D, Fan2D, Geometry, Parallel2D, Parallel3D, VolumeGrid
from algorithms.io.gltf import metres_per_unit  # numpy only; trimesh is imported when writing
from algorithms.json_kinds import NoKindCoercion

MAX_ANGLES = 100_000
MAX_ANGLE_DEG = 1e6  # a few thousand turns: larger values are a unit or typing mistake
MAX_DET = 65_536


class AngleRange(NoKindCoercion):
    """Evenly spaced angles in degrees, like numpy.linspace."""

    model_config = ConfigDict(extra="forbid")
    start: float
    stop: float
    count: Annotated[int, Field(ge=1, le=MAX_ANGLES)]
    endpoint: bool = False

    def degrees(self) -> list[float]:
        return [
            float(a) for a in np.linspace(self.start, self.stop, self.count, endpoint=self.endpoint)
        ]


class Detector2D(NoKindCoercion):
    model_config = ConfigDict(extra="forbid")
    count: Annotated[int, Field(ge=1, le=MAX_DET)]
    spacing: PositiveFloat = 1.0


class Detector3D(NoKindCoercion):
    model_config = ConfigDict(extra="forbid")
    rows: Annotated[int, Field(ge=1, le=MAX_DET)]
    cols: Annotated[int, Field(ge=1, le=MAX_DET)]
    spacing: tuple[PositiveFloat, PositiveFloat] | PositiveFloat = (1.0, 1.0)

    def spacing_pair(self) -> tuple[float, float]:
        if isinstance(self.spacing, tuple):
            return (float(self.spacing[0]), float(self.spacing[1]))
        return (float(self.spacing), float(self.spacing))


class VolumeSpec(NoKindCoercion):
    model_config = ConfigDict(extra="forbid")
    shape: list[Annotated[int, Field(ge=1, le=MAX_DET)]] = Field(min_length=2, max_length=3)
    voxel_size: list[PositiveFloat] | PositiveFloat = 1.0

    @model_validator(mode="after")
    def _check_sizes(self) -> VolumeSpec:
        if isinstance(self.voxel_size, list) and len(self.voxel_size) != len(self.shape):
            raise ValueError(
                f"volume.voxel_size has {len(self.voxel_size)} entries, shape has {len(self.shape)}"
            )
        return self

    def grid(self) -> VolumeGrid:
        vs = self.voxel_size
        sizes = [float(v) for v in vs] if isinstance(vs, list) else [float(vs)] * len(self.shape)
        if len(sizes) != len(self.shape):
            raise ValueError(
                f"volume.voxel_size has {len(sizes)} entries, shape has {len(self.shape)}"
            )
        return VolumeGrid(shape=tuple(self.shape), voxel_size=tuple(sizes))


def _detector_kind(value: Any) -> str:
    """Which detector model validates ``value``: a 3D one has rows or cols, a 2D one a count.

    Picking one (rather than trying both) makes a mistake in a 3D detector name its own fields,
    not the 2D model's ("count: Field required").
    """
    if isinstance(value, Detector3D):
        return "3d"
    if isinstance(value, dict) and ("rows" in value or "cols" in value):
        return "3d"
    return "2d"


class GeometrySpec(NoKindCoercion):
    """Geometry JSON version 1 (contract §1). ``to_geometry()`` gives the frozen domain object."""

    model_config = ConfigDict(extra="forbid")
    version: Literal[1] = 1
    type: Literal["parallel2d", "fan2d", "parallel3d", "cone3d"]
    angles_deg: list[float] | AngleRange
    detector: Annotated[
        Annotated[Detector2D, Tag("2d")] | Annotated[Detector3D, Tag("3d")],
        Discriminator(_detector_kind),
    ]
    center_offset: float | Literal["auto"] = 0.0
    source_origin: PositiveFloat | None = None
    origin_detector: Annotated[float, Field(ge=0)] | None = None
    volume: VolumeSpec | None = None
    units: str = Field(default="mm", max_length=16)

    @field_validator("units")
    @classmethod
    def _known_length_unit(cls, units: str) -> str:
        # the unit table of the mesh writer: a unit it cannot convert would fail after a whole fit
        metres_per_unit(units)
        return units

    @model_validator(mode="after")
    def _check(self) -> GeometrySpec:
        is3d = self.type in ("parallel3d", "cone3d")
        if is3d and not isinstance(self.detector, Detector3D):
            raise ValueError(f"a {self.type} detector needs rows, cols and spacing [row, col]")
        if not is3d and not isinstance(self.detector, Detector2D):
            raise ValueError(f"a {self.type} detector needs count and spacing")
        if self.type in ("fan2d", "cone3d"):
            if self.source_origin is None or self.origin_detector is None:
                raise ValueError(f"a {self.type} geometry needs source_origin and origin_detector")
        elif self.source_origin is not None or self.origin_detector is not None:
            raise ValueError(f"source_origin / origin_detector make no sense for {self.type}")
        angles = self.angle_list_deg()
        if len(angles) == 0:
            raise ValueError("angles_deg is empty")
        if len(angles) > MAX_ANGLES:
            raise ValueError(f"at most {MAX_ANGLES} angles")
        if not all(math.isfinite(a) for a in angles):
            raise ValueError("angles_deg must be finite")
        if max(abs(a) for a in angles) > MAX_ANGLE_DEG:
            raise ValueError(f"angles_deg must lie within ±{MAX_ANGLE_DEG:g} degrees")
        if self.volume is not None and len(self.volume.shape) != (3 if is3d else 2):
            raise ValueError(f"volume.shape must have {3 if is3d else 2} entries for {self.type}")
        if isinstance(self.center_offset, float) and not math.isfinite(self.center_offset):
            raise ValueError("center_offset must be finite")
        # The domain object's own checks (axis on the detector, source outside the grid, …), so
        # an impossible geometry is refused where it is given, not when a job first builds it.
        self.to_geometry(center_offset=0.0 if self.center_offset == "auto" else None)
        return self

    def angle_list_deg(self) -> list[float]:
        if isinstance(self.angles_deg, AngleRange):
            return self.angles_deg.degrees()
        return list(self.angles_deg)

    @property
    def needs_center_estimate(self) -> bool:
        return self.center_offset == "auto"

    @property
    def data_shape(self) -> tuple[int, ...]:
        """Expected data shape: (angles, detector) in 2D, (angles, rows, cols) in 3D."""
        n = len(self.angle_list_deg())
        if isinstance(self.detector, Detector3D):
            return (n, self.detector.rows, self.detector.cols)
        return (n, self.detector.count)

    def _default_volume(self) -> VolumeGrid:
        mag = 1.0
        if self.source_origin is not None and self.origin_detector is not None:
            mag = (self.source_origin + self.origin_detector) / self.source_origin
        if isinstance(self.detector, Detector3D):
            rs, cs = self.detector.spacing_pair()
            return VolumeGrid(
                shape=(self.detector.rows, self.detector.cols, self.detector.cols),
                voxel_size=(rs / mag, cs / mag, cs / mag),
            )
        d = self.detector
        return VolumeGrid(shape=(d.count, d.count), voxel_size=(d.spacing / mag, d.spacing / mag))

    def to_geometry(self, center_offset: float | None = None) -> Geometry:
        """Domain object; ``center_offset`` must be given when the JSON says ``"auto"``."""
        if self.center_offset == "auto":
            if center_offset is None:
                raise ValueError('center_offset is "auto" but no estimate was supplied')
            offset = float(center_offset)
        else:
            offset = float(self.center_offset) if center_offset is None else float(center_offset)
        vol = self.volume.grid() if self.volume is not None else self._default_volume()
        angles = tuple(math.radians(a) for a in self.angle_list_deg())
        common: dict[str, Any] = {
            "angles": angles,
            "volume": vol,
            "center_offset": offset,
            "units": self.units,
        }
        if isinstance(self.detector, Detector3D):
            d3 = self.detector
            spacing = d3.spacing_pair()
            if self.type == "parallel3d":
                return Parallel3D(det_rows=d3.rows, det_cols=d3.cols, det_spacing=spacing, **common)
            return Cone3D(
                det_rows=d3.rows,
                det_cols=d3.cols,
                det_spacing=spacing,
                source_origin=float(self.source_origin or 0),
                origin_detector=float(self.origin_detector or 0),
                **common,
            )
        d2 = self.detector
        if self.type == "parallel2d":
            return Parallel2D(det_count=d2.count, det_spacing=d2.spacing, **common)
        return Fan2D(
            det_count=d2.count,
            det_spacing=d2.spacing,
            source_origin=float(self.source_origin or 0),
            origin_detector=float(self.origin_detector or 0),
            **common,
        )


def parse_geometry(data: dict[str, Any] | str) -> GeometrySpec:
    """Validate geometry JSON (a dict or a JSON string); raises pydantic.ValidationError."""
    if isinstance(data, str):
        return GeometrySpec.model_validate_json(data)
    return GeometrySpec.model_validate(data)


def geometry_from_json(data: dict[str, Any] | str, center_offset: float | None = None) -> Geometry:
    """Geometry JSON -> frozen domain object."""
    return parse_geometry(data).to_geometry(center_offset=center_offset)


def geometry_to_json(geometry: Geometry) -> dict[str, Any]:
    """Frozen domain object -> geometry JSON (explicit angle list in degrees)."""
    out: dict[str, Any] = {
        "version": 1,
        "type": geometry.type,
        "angles_deg": [math.degrees(a) for a in geometry.angles],
        "center_offset": geometry.center_offset,
        "volume": {
            "shape": list(geometry.volume.shape),
            "voxel_size": list(geometry.volume.voxel_size),
        },
        "units": geometry.units,
    }
    if isinstance(geometry, Parallel3D | Cone3D):
        out["detector"] = {
            "rows": geometry.det_rows,
            "cols": geometry.det_cols,
            "spacing": list(geometry.det_spacing),
        }
    else:
        out["detector"] = {"count": geometry.det_count, "spacing": geometry.det_spacing}
    if isinstance(geometry, Fan2D | Cone3D):
        out["source_origin"] = geometry.source_origin
        out["origin_detector"] = geometry.origin_detector
    return out
