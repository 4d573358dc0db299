"""Detector supersampling: how many rays per detector pixel so that no voxel falls between rays.

One ray per detector pixel (the Joseph model) is right while a detector pixel, seen at the
rotation axis, is no wider than a voxel. When it is wider (a reconstruction grid finer than the
detector, binned projections), neighbouring rays skip voxels: those voxels are only reached by
the interpolation weights of far rays, and iterative reconstructions show a fine moire of
stripes. Averaging k rays spread evenly over the pixel width (k = ceil(pixel / voxel)) models
the detector's area integration instead and reaches every voxel; with k = 1 nothing changes.
"""

from __future__ import annotations

import math

from algorithms.geometry import Cone3D, Fan2D, Geometry, Parallel2D, Parallel3D

MAX_RAYS_PER_AXIS = 4  # bounds the cost: at most 4 rays per pixel in 2D, 16 in 3D


def _rays_for(pitch_at_axis: float, voxel: float) -> int:
    # a 0.1 % tolerance keeps pitch == voxel (up to rounding) at one ray
    return max(1, min(MAX_RAYS_PER_AXIS, math.ceil(pitch_at_axis / voxel - 1e-3)))


def rays_per_pixel(geometry: Geometry) -> tuple[int, int]:
    """(column, row) rays per detector pixel; the row count is 1 in 2D."""
    magnification = geometry.magnification if isinstance(geometry, Fan2D | Cone3D) else 1.0
    if isinstance(geometry, Parallel2D | Fan2D):
        voxel = min(geometry.volume.voxel_size)
        return _rays_for(geometry.det_spacing / magnification, voxel), 1
    assert isinstance(geometry, Parallel3D | Cone3D)
    vz, vy, vx = geometry.volume.voxel_size
    row_pitch, col_pitch = (s / magnification for s in geometry.det_spacing)
    return _rays_for(col_pitch, min(vy, vx)), _rays_for(row_pitch, vz)


def _offsets(k: int) -> list[float]:
    """Centres of k equal parts of a pixel, in pixels from its centre."""
    return [(m + 0.5) / k - 0.5 for m in range(k)]


def subpixel_offsets(geometry: Geometry) -> list[tuple[float, float]]:
    """(column, row) offsets of the rays of each detector pixel; [(0, 0)] without supersampling."""
    k_col, k_row = rays_per_pixel(geometry)
    return [(c, r) for r in _offsets(k_row) for c in _offsets(k_col)]


def column_offsets(geometry: Geometry) -> list[float]:
    """Column offsets only (the in-plane rays of a 2D or per-slice matrix)."""
    return _offsets(rays_per_pixel(geometry)[0])


def row_offsets(geometry: Parallel3D) -> list[float]:
    """Row offsets only (parallel3d's row-to-slice interpolation)."""
    return _offsets(rays_per_pixel(geometry)[1])
