"""3D cone-beam (circular orbit, flat detector) Joseph projector, matrix-free (see ``_raydriven``)."""

from __future__ import annotations

import torch

from algorithms.geometry import Cone3D
from algorithms.operators._raydriven import RayDrivenProjector


class Cone3DProjector(RayDrivenProjector):
    """(nz, ny, nx) -> (angles, rows, cols) for a ``Cone3D`` geometry, and its exact adjoint."""

    def __init__(self, geometry: Cone3D, device: str | torch.device = "cpu") -> None:
        if not isinstance(geometry, Cone3D):
            raise TypeError(f"Cone3DProjector needs a Cone3D geometry, got {type(geometry)}")
        super().__init__(geometry, device)
