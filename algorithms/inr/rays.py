"""Rays clipped to the volume box in normalised coordinates, and their mid-point samples (paper C eq. 2-4)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from algorithms.geometry import Geometry, VolumeGrid
from algorithms.rays import ray_bundle


def geometry_rays(geometry: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """(origins, unit directions), float64, shape (*data_shape, ndim), world (x, y[, z]) frame.

    The projector team's ``ray_bundle``, so the network and the image projectors see the same rays.
    """
    origins, directions = ray_bundle(geometry)
    return np.asarray(origins, dtype=np.float64), np.asarray(directions, dtype=np.float64)


def domain_half_extent(grid: VolumeGrid) -> np.ndarray:
    """Half extent of the volume box per world axis, ordered (x, y[, z])."""
    extent = np.array(grid.shape, dtype=np.float64) * np.array(grid.voxel_size)
    return extent[::-1] / 2.0  # (nz, ny, nx) order -> (x, y, z)


def domain_scale(grid: VolumeGrid) -> float:
    """World length mapped to 1 in normalised units: the largest half extent (isotropic)."""
    return float(domain_half_extent(grid).max())


@dataclass(frozen=True)
class RaySet:
    """All measured rays in normalised coordinates, as float32 tensors on one device.

    ``origins`` and ``directions`` have shape (M, d) (unit directions); ``t_near`` and ``t_far``
    (M,) are where each ray enters and leaves the volume box (t_far = t_near for rays that miss it).
    """

    origins: torch.Tensor
    directions: torch.Tensor
    t_near: torch.Tensor
    t_far: torch.Tensor

    @property
    def count(self) -> int:
        return int(self.origins.shape[0])

    def subset(self, index: torch.Tensor) -> RaySet:
        return RaySet(
            self.origins[index], self.directions[index], self.t_near[index], self.t_far[index]
        )


def clip_rays(
    origins: np.ndarray, directions: np.ndarray, half_extent: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Slab-method entry and exit parameters of rays through the box |x_j| <= half_extent_j."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / directions
        t1 = (-half_extent - origins) * inv
        t2 = (half_extent - origins) * inv
    lo = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
    hi = np.where(np.isnan(t2), np.inf, np.maximum(t1, t2))
    # An axis-parallel ray (direction 0 on an axis) is inside that slab iff |origin| <= half extent.
    parallel = directions == 0
    inside = np.abs(origins) <= half_extent
    lo = np.where(parallel, np.where(inside, -np.inf, np.inf), lo)
    hi = np.where(parallel, np.where(inside, np.inf, -np.inf), hi)
    t_near, t_far = lo.max(axis=-1), hi.min(axis=-1)
    t_far = np.maximum(t_far, t_near)
    miss = ~np.isfinite(t_near) | ~np.isfinite(t_far)
    t_near = np.where(miss, 0.0, t_near)
    t_far = np.where(miss, 0.0, t_far)
    return t_near, t_far


def make_ray_set(
    geometry: Geometry,
    device: torch.device | str = "cpu",
    origins: np.ndarray | None = None,
    directions: np.ndarray | None = None,
) -> RaySet:
    """Every detector pixel's ray (data order, flattened) clipped to the volume, normalised units."""
    if origins is None or directions is None:
        origins, directions = geometry_rays(geometry)
    ndim = geometry.volume.ndim
    o = np.asarray(origins, dtype=np.float64).reshape(-1, ndim)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, ndim)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    scale = domain_scale(geometry.volume)
    half = domain_half_extent(geometry.volume) / scale
    o = o / scale
    # Move each origin to the foot of the perpendicular from the centre: t stays O(1), float32-safe.
    o = o - np.sum(o * d, axis=-1, keepdims=True) * d
    t_near, t_far = clip_rays(o, d, half)

    def tensor(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32, device=device)

    return RaySet(tensor(o), tensor(d), tensor(t_near), tensor(t_far))


def sample_points(rays: RaySet, samples: int | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mid-point samples x_k = a + δ/2 + (k-1)δ, δ = (b - a)/N (eq. 4), shape (B, N, d); and δ (B,).

    ``samples`` is N, or a (B, N) tensor of positions in interval units (k + 1/2 gives eq. 4;
    k + u_k with u_k ~ U(0, 1) gives stratified samples, an unbiased estimate of the integral).
    """
    if isinstance(samples, int):
        n = samples
        k = torch.arange(n, device=rays.t_near.device, dtype=rays.t_near.dtype)
        offsets = (k + 0.5).expand(rays.count, n)
    else:
        offsets, n = samples, int(samples.shape[-1])
    delta = (rays.t_far - rays.t_near) / n
    t = rays.t_near[:, None] + offsets * delta[:, None]
    points = rays.origins[:, None, :] + t[..., None] * rays.directions[:, None, :]
    return points, delta
