"""2D parallel-beam Joseph projector (sparse system matrix), the counterpart of ASTRA's ``linear``."""

from __future__ import annotations

from algorithms.geometry import Parallel2D
from algorithms.operators._projector2d import Projector2D


class Parallel2DProjector(Projector2D):
    """Forward projection (ny, nx) -> (angles, detector) of a ``Parallel2D`` geometry and its adjoint."""

    geometry_type = Parallel2D
