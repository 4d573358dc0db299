"""``make_projector``: the matched forward/adjoint projector of any geometry."""

from __future__ import annotations

import torch

from algorithms.geometry import Cone3D, Fan2D, Geometry, Parallel2D, Parallel3D
from algorithms.operators.base import LinearOperator
from algorithms.operators.cone3d import Cone3DProjector
from algorithms.operators.fan2d import Fan2DProjector
from algorithms.operators.parallel2d import Parallel2DProjector
from algorithms.operators.parallel3d import Parallel3DProjector


def make_projector(geometry: Geometry, device: str | torch.device = "cpu") -> LinearOperator:
    """Forward projector volume -> data of ``geometry`` (Joseph discretisation) with exact adjoint.

    Domain ``geometry.volume.shape``; range ``geometry.data_shape``; both accept leading batch
    axes (e.g. spectral bins). 2D and parallel3d use a cached sparse matrix (built on the first
    call for a geometry); cone3d is matrix-free.
    """
    if isinstance(geometry, Parallel2D):
        return Parallel2DProjector(geometry, device)
    if isinstance(geometry, Fan2D):
        return Fan2DProjector(geometry, device)
    if isinstance(geometry, Parallel3D):
        return Parallel3DProjector(geometry, device)
    if isinstance(geometry, Cone3D):
        return Cone3DProjector(geometry, device)
    raise TypeError(f"no projector for {type(geometry).__name__}")
