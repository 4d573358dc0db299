"""Frozen geometry value objects: the volume grid and the four acquisition geometries (contract §1).

World frame (the ASTRA Toolbox's): origin at the centre of the volume grid; x along increasing
column index, y along *decreasing* row index (row 0 of an image at +y), z along increasing slice
index. Voxel centres sit at (index - (n - 1)/2) * voxel_size (negated for y). For angle theta a
parallel ray travels along (sin t, -cos t, 0) and the detector column axis is (cos t, sin t, 0), so
theta = 0 integrates along y (column sums) and increasing theta turns counter-clockwise. Detector
pixel centres sit at (index - (n - 1)/2) * spacing; ``center_offset`` (detector pixels, positive
towards increasing column) shifts where the rotation axis lands on the detector. In 3D the rotation
axis is z and detector row r looks at height (r - (rows - 1)/2) * row_spacing (no flip).

Angles are radians inside this module; the JSON edge (``geometry_schema``) speaks degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar, Literal

import numpy as np

GeometryType = Literal["parallel2d", "fan2d", "parallel3d", "cone3d"]


def _positive(name: str, value: float) -> None:
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def _check_distances(source_origin: float, origin_detector: float) -> None:
    """Source and detector distances of a divergent-beam geometry."""
    _positive("source_origin", source_origin)
    if not np.isfinite(origin_detector) or origin_detector < 0:
        raise ValueError(f"origin_detector must be >= 0, got {origin_detector!r}")


def _check_axis_on_detector(center_offset: float, columns: int) -> None:
    """The rotation axis must project onto the detector (|offset| <= half its width in pixels)."""
    if abs(center_offset) > columns / 2.0:
        raise ValueError(
            f"center_offset {center_offset:g} puts the rotation axis outside the {columns}-pixel "
            f"detector (at most ±{columns / 2:g} pixels from its centre)"
        )


def _check_detector_pitch(pitch_at_axis: float, volume: VolumeGrid) -> None:
    """A detector pixel (at the rotation axis) must be narrower than the grid's in-plane width.

    Each pixel is one ray: a wider pitch leaves at most one ray per angle through the grid, or
    none (then every iterative method returns zeros), almost always a unit mix-up.
    """
    ny, nx = volume.shape[-2:]
    vy, vx = volume.voxel_size[-2:]
    width = max(ny * vy, nx * vx)
    if pitch_at_axis > width:
        raise ValueError(
            f"the detector pixel pitch at the rotation axis ({pitch_at_axis:g}) is wider than "
            f"the volume grid ({width:g}): the rays would sample the grid at most once per angle; "
            "check that the detector spacing and voxel_size use the same unit"
        )


@dataclass(frozen=True, kw_only=True)
class VolumeGrid:
    """Reconstruction grid: ``shape`` (ny, nx) or (nz, ny, nx), ``voxel_size`` per axis in the same order."""

    shape: tuple[int, ...]
    voxel_size: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.shape) not in (2, 3):
            raise ValueError(f"volume shape must have 2 or 3 axes, got {self.shape}")
        if len(self.voxel_size) != len(self.shape):
            raise ValueError(
                f"voxel_size has {len(self.voxel_size)} entries but shape has {len(self.shape)} axes"
            )
        for n in self.shape:
            if int(n) != n or n < 1:
                raise ValueError(
                    f"volume shape entries must be positive integers, got {self.shape}"
                )
        for v in self.voxel_size:
            _positive("voxel_size", v)
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        object.__setattr__(self, "voxel_size", tuple(float(v) for v in self.voxel_size))

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def num_voxels(self) -> int:
        return int(np.prod(self.shape))

    def x_centers(self) -> np.ndarray:
        """World x of each column centre."""
        nx, vx = self.shape[-1], self.voxel_size[-1]
        return (np.arange(nx) - (nx - 1) / 2.0) * vx

    def y_centers(self) -> np.ndarray:
        """World y of each row centre (row 0 at +y)."""
        ny, vy = self.shape[-2], self.voxel_size[-2]
        return -(np.arange(ny) - (ny - 1) / 2.0) * vy

    def z_centers(self) -> np.ndarray:
        """World z of each slice centre (3D grids only)."""
        if self.ndim != 3:
            raise ValueError("z_centers needs a 3D volume grid")
        nz, vz = self.shape[0], self.voxel_size[0]
        return (np.arange(nz) - (nz - 1) / 2.0) * vz

    def with_shape(self, shape: tuple[int, ...]) -> VolumeGrid:
        """The same physical extent sampled on ``shape`` (e.g. an upsampled grid)."""
        if len(shape) != self.ndim:
            raise ValueError(f"shape {shape} has a different number of axes than {self.shape}")
        extent = [n * v for n, v in zip(self.shape, self.voxel_size, strict=True)]
        return VolumeGrid(
            shape=tuple(shape), voxel_size=tuple(e / n for e, n in zip(extent, shape, strict=True))
        )


@dataclass(frozen=True, kw_only=True)
class _Base:
    angles: tuple[float, ...]
    volume: VolumeGrid
    center_offset: float = 0.0
    units: str = "mm"

    type: ClassVar[GeometryType]
    ndim: ClassVar[int]

    def __post_init__(self) -> None:
        if len(self.angles) == 0:
            raise ValueError("the angle list is empty")
        angles = tuple(float(a) for a in self.angles)
        if not all(np.isfinite(angles)):
            raise ValueError("angles must be finite")
        object.__setattr__(self, "angles", angles)
        if not np.isfinite(self.center_offset):
            raise ValueError(f"center_offset must be finite, got {self.center_offset!r}")
        if self.volume.ndim != self.ndim:
            raise ValueError(
                f"a {self.type} geometry needs a {self.ndim}D volume, got shape {self.volume.shape}"
            )

    @property
    def num_angles(self) -> int:
        return len(self.angles)

    def _column_pitch(self) -> float:
        """Detector column spacing (world units, at the detector)."""
        raise NotImplementedError

    def angles_array(self) -> np.ndarray:
        """Angles in radians as float64, shape (angles,)."""
        return np.asarray(self.angles, dtype=np.float64)


@dataclass(frozen=True, kw_only=True)
class _Divergent(_Base):
    """A point source: distances source-to-origin and origin-to-detector (fan and cone beam)."""

    source_origin: float
    origin_detector: float

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_distances(self.source_origin, self.origin_detector)
        ny, nx = self.volume.shape[-2:]
        vy, vx = self.volume.voxel_size[-2:]
        inner = 0.5 * min(ny * vy, nx * vx)
        if self.source_origin <= inner:
            # the source would sit inside the object at every angle: almost always a unit mix-up
            raise ValueError(
                f"the source (source_origin {self.source_origin:g}) lies inside the volume grid "
                f"(in-plane half width {inner:g}); check that the distances and voxel_size use "
                "the same unit"
            )
        _check_detector_pitch(self._column_pitch() / self.magnification, self.volume)

    @property
    def magnification(self) -> float:
        return (self.source_origin + self.origin_detector) / self.source_origin


@dataclass(frozen=True, kw_only=True)
class _Flat2D(_Base):
    det_count: int
    det_spacing: float = 1.0

    ndim: ClassVar[int] = 2

    def __post_init__(self) -> None:
        super().__post_init__()
        if int(self.det_count) != self.det_count or self.det_count < 1:
            raise ValueError(f"detector count must be a positive integer, got {self.det_count!r}")
        object.__setattr__(self, "det_count", int(self.det_count))
        _positive("detector spacing", self.det_spacing)
        object.__setattr__(self, "det_spacing", float(self.det_spacing))
        _check_axis_on_detector(self.center_offset, self.det_count)
        if not isinstance(self, _Divergent):  # divergent beams check it at the axis themselves
            _check_detector_pitch(self.det_spacing, self.volume)

    def _column_pitch(self) -> float:
        return float(self.det_spacing)

    @property
    def sinogram_shape(self) -> tuple[int, int]:
        """(angles, detector)."""
        return (self.num_angles, int(self.det_count))

    @property
    def data_shape(self) -> tuple[int, ...]:
        return self.sinogram_shape

    def det_centers(self) -> np.ndarray:
        """Detector pixel centres u (world units), float64, shape (detector,)."""
        n = int(self.det_count)
        return (np.arange(n) - (n - 1) / 2.0) * self.det_spacing

    def axis_u(self) -> float:
        """Where the rotation axis lands on the detector (world units)."""
        return self.center_offset * self.det_spacing

    def with_angles(self, angles: tuple[float, ...]):  # noqa: ANN201 - same type as self
        return replace(self, angles=tuple(angles))

    def with_center_offset(self, center_offset: float):  # noqa: ANN201
        return replace(self, center_offset=float(center_offset))


@dataclass(frozen=True, kw_only=True)
class Parallel2D(_Flat2D):
    """2D parallel beam."""

    type: ClassVar[GeometryType] = "parallel2d"


@dataclass(frozen=True, kw_only=True)
class Fan2D(_Divergent, _Flat2D):
    """2D fan beam with a flat detector; source and detector on opposite sides of the origin (ASTRA fanflat)."""

    type: ClassVar[GeometryType] = "fan2d"


@dataclass(frozen=True, kw_only=True)
class _Flat3D(_Base):
    det_rows: int
    det_cols: int
    det_spacing: tuple[float, float] = (1.0, 1.0)  # (row_spacing, col_spacing)

    ndim: ClassVar[int] = 3

    def __post_init__(self) -> None:
        super().__post_init__()
        for name, n in (("rows", self.det_rows), ("cols", self.det_cols)):
            if int(n) != n or n < 1:
                raise ValueError(f"detector {name} must be a positive integer, got {n!r}")
        object.__setattr__(self, "det_rows", int(self.det_rows))
        object.__setattr__(self, "det_cols", int(self.det_cols))
        if len(self.det_spacing) != 2:
            raise ValueError("3D detector spacing is [row_spacing, col_spacing]")
        for s in self.det_spacing:
            _positive("detector spacing", s)
        object.__setattr__(self, "det_spacing", tuple(float(s) for s in self.det_spacing))
        _check_axis_on_detector(self.center_offset, self.det_cols)
        if not isinstance(self, _Divergent):
            _check_detector_pitch(self.det_spacing[1], self.volume)

    def _column_pitch(self) -> float:
        return float(self.det_spacing[1])

    @property
    def data_shape(self) -> tuple[int, int, int]:
        """(angles, rows, cols), the Data Exchange layout."""
        return (self.num_angles, int(self.det_rows), int(self.det_cols))

    def det_col_centers(self) -> np.ndarray:
        n = int(self.det_cols)
        return (np.arange(n) - (n - 1) / 2.0) * self.det_spacing[1]

    def det_row_centers(self) -> np.ndarray:
        """Height (world z) each detector row looks at, for unit magnification."""
        n = int(self.det_rows)
        return (np.arange(n) - (n - 1) / 2.0) * self.det_spacing[0]

    def axis_u(self) -> float:
        return self.center_offset * self.det_spacing[1]

    def with_angles(self, angles: tuple[float, ...]):  # noqa: ANN201
        return replace(self, angles=tuple(angles))

    def with_center_offset(self, center_offset: float):  # noqa: ANN201
        return replace(self, center_offset=float(center_offset))


@dataclass(frozen=True, kw_only=True)
class Parallel3D(_Flat3D):
    """3D parallel beam rotating about z (tilt series included)."""

    type: ClassVar[GeometryType] = "parallel3d"

    @property
    def one_slice_per_row(self) -> bool:
        """Each volume slice is seen by exactly one detector row (same count and pitch), so the
        problem splits into independent 2D slices; otherwise rows interpolate between slices."""
        return self.volume.shape[0] == self.det_rows and math.isclose(
            self.volume.voxel_size[0], self.det_spacing[0]
        )

    def slice_geometry(self) -> Parallel2D:
        """The 2D geometry of one detector row / volume slice (slice-separable algorithms)."""
        vol = VolumeGrid(shape=self.volume.shape[1:], voxel_size=self.volume.voxel_size[1:])
        return Parallel2D(
            angles=self.angles,
            det_count=self.det_cols,
            det_spacing=self.det_spacing[1],
            center_offset=self.center_offset,
            volume=vol,
            units=self.units,
        )


@dataclass(frozen=True, kw_only=True)
class Cone3D(_Divergent, _Flat3D):
    """3D cone beam, circular orbit about z, flat detector."""

    type: ClassVar[GeometryType] = "cone3d"


Geometry = Parallel2D | Fan2D | Parallel3D | Cone3D


def rescaled(geometry: Geometry, factor: float, units: str) -> Geometry:
    """The same acquisition with every length multiplied by ``factor`` and labelled ``units``
    (e.g. cm -> mm: factor 10); pixel counts and the centre offset (in pixels) are unchanged."""
    _positive("scale factor", factor)
    grid = geometry.volume
    volume = VolumeGrid(shape=grid.shape, voxel_size=tuple(v * factor for v in grid.voxel_size))
    changes: dict[str, object] = {"volume": volume, "units": units}
    if isinstance(geometry, _Flat2D):
        changes["det_spacing"] = geometry.det_spacing * factor
    else:
        changes["det_spacing"] = tuple(s * factor for s in geometry.det_spacing)
    if isinstance(geometry, _Divergent):
        changes["source_origin"] = geometry.source_origin * factor
        changes["origin_detector"] = geometry.origin_detector * factor
    return replace(geometry, **changes)  # type: ignore[arg-type]


GEOMETRY_TYPES: dict[str, type] = {
    "parallel2d": Parallel2D,
    "fan2d": Fan2D,
    "parallel3d": Parallel3D,
    "cone3d": Cone3D,
}
