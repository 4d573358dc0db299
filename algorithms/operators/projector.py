"""``make_projector``: the matched forward/adjoint projector of any geometry."""

from __future__ import annotations

from typing import Literal

import torch

from algorithms.geometry import Cone3D, Fan2D, Geometry, Parallel2D, Parallel3D
from algorithms.operators._raydriven import RayDrivenProjector
from algorithms.operators._subpixels import rays_per_pixel
from algorithms.operators.base import LinearOperator
from algorithms.operators.cone3d import Cone3DProjector
from algorithms.operators.fan2d import Fan2DProjector
from algorithms.operators.parallel2d import Parallel2DProjector
from algorithms.operators.parallel3d import Parallel3DProjector

# Above this many (upper-bound) matrix entries the system matrix, stored with its transpose at
# 8 bytes per entry each, would exceed ~2.4 GB: such problems run matrix-free instead.
MATRIX_ENTRY_LIMIT = 150_000_000

Method = Literal["auto", "matrix", "matrix-free"]


def matrix_entries(geometry: Geometry) -> int:
    """Upper bound of the non-zeros of the (2D or per-slice) Joseph system matrix.

    k rays per detector pixel one voxel apart share entries: k + 1 per plane instead of 2 k.
    """
    if isinstance(geometry, Parallel2D | Fan2D):
        per_plane = rays_per_pixel(geometry)[0] + 1
        return geometry.num_angles * geometry.det_count * per_plane * max(geometry.volume.shape)
    if isinstance(geometry, Parallel3D):
        return matrix_entries(geometry.slice_geometry())
    return 0  # cone3d never stores a matrix


def make_projector(
    geometry: Geometry, device: str | torch.device = "cpu", method: Method = "auto"
) -> LinearOperator:
    """Forward projector volume -> data of ``geometry`` (Joseph discretisation) with exact adjoint.

    Domain ``geometry.volume.shape``; range ``geometry.data_shape``; both accept leading batch
    axes (e.g. spectral bins). ``method="auto"``: 2D and parallel3d use a cached sparse matrix
    (built on the first call for a geometry) unless it would exceed ``MATRIX_ENTRY_LIMIT``
    entries, then the matrix-free ray-driven projector (same weights, slower per call, no build);
    cone3d is always matrix-free.
    """
    if method not in ("auto", "matrix", "matrix-free"):
        raise ValueError(f"method must be 'auto', 'matrix' or 'matrix-free', got {method!r}")
    if isinstance(geometry, Cone3D):
        return Cone3DProjector(geometry, device)
    if not isinstance(geometry, Parallel2D | Fan2D | Parallel3D):
        raise TypeError(f"no projector for {type(geometry).__name__}")
    too_big = matrix_entries(geometry) > MATRIX_ENTRY_LIMIT
    if method == "matrix-free" or (method == "auto" and too_big):
        return RayDrivenProjector(geometry, device)
    if isinstance(geometry, Parallel2D):
        return Parallel2DProjector(geometry, device)
    if isinstance(geometry, Fan2D):
        return Fan2DProjector(geometry, device)
    return Parallel3DProjector(geometry, device)
