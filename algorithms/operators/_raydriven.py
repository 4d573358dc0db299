"""Matrix-free ray-driven Joseph projector for any geometry, with torch grid_sample.

Each ray (from ``rays.ray_bundle``) is sampled where it crosses the centre plane of every voxel
row (y = y_i) when it runs closer to the y axis ("steep"), else of every voxel column (x = x_j),
with bilinear interpolation in the two remaining axes (zero outside the volume) and weight
voxel_size / |d_dominant| per sample: the 3D form of the 2D Joseph matrix in ``_joseph`` (a 2D
geometry is a volume of one slice, so the interpolation is linear and the result identical).

Each voxel plane is a 2D image, so one batched 2D ``grid_sample`` (planes as the batch axis) does
all the interpolation of a chunk of angles; along a ray the in-plane sample coordinates are affine
in the plane position, so the sampling grid costs two multiply-adds per sample. The adjoint is
``grid_sample``'s input gradient, the exact transpose of the same weights. A detector pixel
wider than a voxel is the mean of several rays across it (``_subpixels``), as in the matrices.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the usual alias

from algorithms.geometry import Geometry
from algorithms.operators._sparse import single_thread_if_small
from algorithms.operators._subpixels import subpixel_offsets
from algorithms.operators.base import LinearOperator, resolve_device
from algorithms.rays import ray_bundle

_SAMPLES_PER_CHUNK = 1 << 23  # (ray, plane) samples per grid_sample call


class _RayGroup:
    """Rays of one chunk sharing a dominant axis: affine sample coordinates and Joseph weights."""

    def __init__(self, index: torch.Tensor, grid: torch.Tensor, weight: torch.Tensor) -> None:
        self.index = index  # (rays,) positions within the chunk
        self.grid = grid  # (planes, rays, 1, 2) normalised (x_in_plane, slice) for grid_sample
        self.weight = weight  # (rays,)


class RayDrivenProjector(LinearOperator):
    """volume.shape -> data_shape for any geometry (matrix-free), and its exact adjoint.

    Internally every problem is 3D: a 2D geometry is a one-slice volume (voxel height 1) seen by
    one detector row at height 0.
    """

    def __init__(self, geometry: Geometry, device: str | torch.device = "cpu") -> None:
        self.geometry = geometry
        self.device = resolve_device(device)
        self.domain_shape = tuple(geometry.volume.shape)
        self.range_shape = tuple(geometry.data_shape)
        flat = geometry.ndim == 2
        self._vol_shape = (1, *self.domain_shape) if flat else self.domain_shape
        self._voxel = (1.0, *geometry.volume.voxel_size) if flat else geometry.volume.voxel_size
        n_a = geometry.num_angles
        n_r, n_c = (1, self.range_shape[1]) if flat else self.range_shape[1:]
        self._data_shape = (n_a, n_r, n_c)
        planes = max(self._vol_shape[1:])
        self._subpixels = subpixel_offsets(geometry)
        rays = n_a * n_r * n_c * len(self._subpixels)
        self._work = rays * planes * 4  # bilinear taps per call and batch item
        self._angles_per_chunk = max(1, _SAMPLES_PER_CHUNK // (n_r * n_c * planes))
        self._chunks: dict[tuple[int, int], tuple[_RayGroup, ...]] = {}
        self._cache_chunks = rays * planes <= 4 * _SAMPLES_PER_CHUNK

    def _chunk_keys(self) -> list[tuple[int, int]]:
        """(sub-ray, first angle) of every chunk of work."""
        starts = range(0, self.geometry.num_angles, self._angles_per_chunk)
        return [(s, start) for s in range(len(self._subpixels)) for start in starts]

    def _groups(self, key: tuple[int, int]) -> tuple[_RayGroup, ...]:
        cached = self._chunks.get(key)
        if cached is not None:
            return cached
        g = self.geometry
        sub, start = key
        stop = min(start + self._angles_per_chunk, g.num_angles)
        origins, directions = ray_bundle(
            g.with_angles(g.angles[start:stop]), subpixel=self._subpixels[sub]
        )
        if g.ndim == 2:  # rays in the z = 0 plane
            origins = np.concatenate([origins, np.zeros_like(origins[..., :1])], axis=-1)
            directions = np.concatenate([directions, np.zeros_like(directions[..., :1])], axis=-1)
        o = torch.from_numpy(origins.reshape(-1, 3))
        d = torch.from_numpy(directions.reshape(-1, 3))
        steep = d[:, 1].abs() >= d[:, 0].abs()
        share = 1.0 / len(self._subpixels)
        groups = tuple(
            _ray_group(
                o,
                d,
                torch.nonzero(mask)[:, 0],
                self._vol_shape,
                self._voxel,
                along_y,
                self.device,
                share,
            )
            for mask, along_y in ((steep, True), (~steep, False))
        )
        if self._cache_chunks:
            self._chunks[key] = groups
        return groups

    def _check(
        self, x: torch.Tensor, shape: tuple[int, ...], inner: tuple[int, ...]
    ) -> tuple[torch.Tensor, tuple]:
        nd = len(shape)
        if tuple(x.shape[x.ndim - nd :]) != shape:
            raise ValueError(f"expected (..., {', '.join(map(str, shape))}), got {tuple(x.shape)}")
        batch = tuple(x.shape[: x.ndim - nd])
        return x.to(device=self.device, dtype=torch.float32).reshape(-1, *inner), batch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        vol, batch = self._check(x, self.domain_shape, self._vol_shape)
        with single_thread_if_small(self._work * vol.shape[0], self.device):
            return self._forward(vol, batch)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        proj, batch = self._check(y, self.range_shape, self._data_shape)
        with single_thread_if_small(self._work * proj.shape[0], self.device):
            return self._adjoint(proj, batch)

    def _forward(self, vol: torch.Tensor, batch: tuple) -> torch.Tensor:
        b = vol.shape[0]
        n_a, n_r, n_c = self._data_shape
        # planes as the batch axis of a 2D grid_sample: (ny, b, nz, nx) and (nx, b, nz, ny)
        by_rows = vol.permute(2, 0, 1, 3).contiguous()
        by_cols = vol.permute(3, 0, 1, 2).contiguous()
        out = torch.zeros((b, n_a * n_r * n_c), device=self.device)
        for key in self._chunk_keys():
            offset = key[1] * n_r * n_c
            for group, planes in zip(self._groups(key), (by_rows, by_cols), strict=True):
                if group.index.numel() == 0:
                    continue
                samples = F.grid_sample(
                    planes, group.grid, mode="bilinear", padding_mode="zeros", align_corners=False
                )  # (planes, b, rays, 1)
                out[:, offset + group.index] += samples.sum(dim=0)[..., 0] * group.weight
        return out.reshape(*batch, *self.range_shape)

    def _adjoint(self, proj: torch.Tensor, batch: tuple) -> torch.Tensor:
        b = proj.shape[0]
        nz, ny, nx = self._vol_shape
        n_a, n_r, n_c = self._data_shape
        flat = proj.reshape(b, -1)
        by_rows = torch.zeros((ny, b, nz, nx), device=self.device)
        by_cols = torch.zeros((nx, b, nz, ny), device=self.device)
        for key in self._chunk_keys():
            offset = key[1] * n_r * n_c
            for group, planes in zip(self._groups(key), (by_rows, by_cols), strict=True):
                if group.index.numel() == 0:
                    continue
                per_ray = flat[:, offset + group.index] * group.weight  # (b, rays)
                grad_out = per_ray[None, :, :, None].expand(planes.shape[0], b, -1, 1)
                grad_in, _ = torch.ops.aten.grid_sampler_2d_backward(
                    grad_out.contiguous(), planes, group.grid, 0, 0, False, [True, False]
                )
                planes += grad_in
        vol = by_rows.permute(1, 2, 0, 3) + by_cols.permute(1, 2, 3, 0)
        return vol.reshape(*batch, *self.domain_shape)


def _ray_group(
    o: torch.Tensor,
    d: torch.Tensor,
    index: torch.Tensor,
    shape: tuple[int, ...],
    voxel: tuple[float, ...],
    along_y: bool,
    device: torch.device,
    share: float = 1.0,
) -> _RayGroup:
    """Sample coordinates of rays ``index`` on every row plane (``along_y``) or column plane;
    ``share`` scales the weights (1 / rays per detector pixel)."""
    nz, ny, nx = shape
    vz, vy, vx = voxel
    o, d = o[index], d[index]
    if along_y:
        k = torch.arange(ny, dtype=torch.float64)
        plane = -(k - (ny - 1) / 2.0) * vy  # world y of row planes
        dom, other, n_other, v_other, sign, v_dom = 1, 0, nx, vx, 1.0, vy
    else:
        k = torch.arange(nx, dtype=torch.float64)
        plane = (k - (nx - 1) / 2.0) * vx  # world x of column planes
        dom, other, n_other, v_other, sign, v_dom = 0, 1, ny, vy, -1.0, vx
    # along the ray, t = (plane - o_dom) / d_dom; in-plane coordinates are affine in plane
    inv = 1.0 / d[:, dom]
    slope_other, slope_z = d[:, other] * inv, d[:, 2] * inv
    base_other = o[:, other] - o[:, dom] * slope_other
    base_z = o[:, 2] - o[:, dom] * slope_z
    # grid_sample's normalised coordinate (align_corners=False) g = (2 idx + 1) / n - 1 of the
    # in-plane index (column for row planes, row for column planes) and of the slice index is
    # affine in the plane position too: g = a + plane * b per ray (float64 here, per ray only)
    a_other = (2 * (sign * base_other / v_other + (n_other - 1) / 2.0) + 1) / n_other - 1
    b_other = 2 * sign * slope_other / (v_other * n_other)
    a_z = (2 * (base_z / vz + (nz - 1) / 2.0) + 1) / nz - 1
    b_z = 2 * slope_z / (vz * nz)
    plane32 = plane.float().to(device)[:, None]
    grid = torch.empty((len(plane), len(index), 1, 2), device=device)
    for axis, (a, b) in enumerate(((a_other, b_other), (a_z, b_z))):
        torch.addcmul(
            a.float().to(device)[None, :],
            plane32,
            b.float().to(device)[None, :],
            out=grid[:, :, 0, axis],
        )
    weight = v_dom * inv.abs() * share
    return _RayGroup(index.to(device), grid, weight.float().to(device))
