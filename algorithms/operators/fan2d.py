"""2D fan-beam (flat detector) Joseph projector, the counterpart of ASTRA's ``line_fanflat``."""

from __future__ import annotations

from algorithms.geometry import Fan2D
from algorithms.operators._projector2d import Projector2D


class Fan2DProjector(Projector2D):
    """Forward projection (ny, nx) -> (angles, detector) of a ``Fan2D`` geometry and its adjoint.

    Each ray runs from the source to the centre of its detector pixel (point-like pixels); the
    data are plain line integrals (no fan-beam weighting).
    """

    geometry_type = Fan2D
