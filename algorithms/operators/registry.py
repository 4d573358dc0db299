"""Every linear operator of the project, small and seeded, for the shared adjointness/norm tests.

Add an entry (a name and a zero-argument factory) when you add an operator;
``tests/operators/test_operator_registry.py`` then checks it.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from algorithms.geometry import Cone3D, Fan2D, Parallel2D, Parallel3D, VolumeGrid
from algorithms.operators.base import LinearOperator


def _angles(count: int, stop_deg: float) -> tuple[float, ...]:
    return tuple(math.radians(stop_deg * k / count) for k in range(count))


def _parallel2d() -> LinearOperator:
    from algorithms.operators.parallel2d import Parallel2DProjector

    grid = VolumeGrid(shape=(24, 20), voxel_size=(1.0, 1.25))
    return Parallel2DProjector(
        Parallel2D(angles=_angles(17, 180.0), det_count=31, center_offset=0.7, volume=grid)
    )


def _fan2d() -> LinearOperator:
    from algorithms.operators.fan2d import Fan2DProjector

    grid = VolumeGrid(shape=(20, 24), voxel_size=(0.5, 0.5))
    geometry = Fan2D(
        angles=_angles(19, 360.0),
        det_count=40,
        det_spacing=0.6,
        source_origin=30.0,
        origin_detector=15.0,
        center_offset=-1.2,
        volume=grid,
    )
    return Fan2DProjector(geometry)


def _parallel3d() -> LinearOperator:
    from algorithms.operators.parallel3d import Parallel3DProjector

    grid = VolumeGrid(shape=(8, 16, 16), voxel_size=(1.0, 1.0, 1.0))
    return Parallel3DProjector(
        Parallel3D(angles=_angles(11, 180.0), det_rows=8, det_cols=20, volume=grid)
    )


def _parallel3d_rows() -> LinearOperator:
    from algorithms.operators.parallel3d import Parallel3DProjector

    grid = VolumeGrid(shape=(10, 12, 12), voxel_size=(1.0, 1.0, 1.0))
    geometry = Parallel3D(
        angles=_angles(7, 120.0), det_rows=7, det_cols=15, det_spacing=(1.5, 1.0), volume=grid
    )
    return Parallel3DProjector(geometry)


def _cone3d() -> LinearOperator:
    from algorithms.operators.cone3d import Cone3DProjector

    grid = VolumeGrid(shape=(12, 14, 16), voxel_size=(1.0, 1.0, 1.0))
    geometry = Cone3D(
        angles=_angles(9, 360.0),
        det_rows=16,
        det_cols=24,
        det_spacing=(1.5, 1.5),
        source_origin=40.0,
        origin_detector=20.0,
        center_offset=0.5,
        volume=grid,
    )
    return Cone3DProjector(geometry)


def _matrix_free(factory: Callable[[], LinearOperator]) -> Callable[[], LinearOperator]:
    """The matrix-free ray-driven projector of the geometry another entry uses."""

    def build() -> LinearOperator:
        from algorithms.operators._raydriven import RayDrivenProjector

        return RayDrivenProjector(factory().geometry)  # type: ignore[attr-defined]

    return build


def _gradient2d() -> LinearOperator:
    from algorithms.operators.gradient import Gradient2D

    return Gradient2D((13, 17))


def _gradient3d() -> LinearOperator:
    from algorithms.operators.gradient import Gradient3D

    return Gradient3D((5, 7, 6))


REGISTRY: list[tuple[str, Callable[[], LinearOperator]]] = [
    ("projector-parallel2d", _parallel2d),
    ("projector-fan2d", _fan2d),
    ("projector-parallel3d", _parallel3d),
    ("projector-parallel3d-row-interpolation", _parallel3d_rows),
    ("projector-cone3d", _cone3d),
    ("projector-parallel2d-matrix-free", _matrix_free(_parallel2d)),
    ("projector-fan2d-matrix-free", _matrix_free(_fan2d)),
    ("projector-parallel3d-matrix-free", _matrix_free(_parallel3d_rows)),
    ("gradient2d", _gradient2d),
    ("gradient3d", _gradient3d),
]


def registered_operators() -> list[tuple[str, Callable[[], LinearOperator]]]:
    """(name, factory) of every registered operator; factories build small seeded instances."""
    return list(REGISTRY)
