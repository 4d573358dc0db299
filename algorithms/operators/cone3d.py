"""3D cone-beam (circular orbit, flat detector) Joseph projector, matrix-free with torch grid_sample.

Each ray (source -> detector pixel centre) is sampled where it crosses the centre plane of every
voxel row (y = y_i) when it runs closer to the y axis, else of every voxel column (x = x_j), with
bilinear interpolation in the two remaining axes (zero outside the volume) and weight
voxel_size / |d_dominant| per sample: the 3D form of the 2D Joseph matrix in ``_joseph``.
``grid_sample`` does the interpolation (its trilinear weights are exactly bilinear because every
sample sits on a voxel-centre plane) and its input gradient is the exact transpose, which is the
adjoint; rays are processed in chunks of angles to bound memory.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812 - the usual alias

from algorithms.geometry import Cone3D
from algorithms.operators.base import LinearOperator, resolve_device
from algorithms.rays import ray_bundle

_POINTS_PER_CHUNK = 1 << 22  # sample points per grid_sample call


class Cone3DProjector(LinearOperator):
    """(nz, ny, nx) -> (angles, rows, cols) for a ``Cone3D`` geometry, and its exact adjoint."""

    def __init__(self, geometry: Cone3D, device: str | torch.device = "cpu") -> None:
        if not isinstance(geometry, Cone3D):
            raise TypeError(f"Cone3DProjector needs a Cone3D geometry, got {type(geometry)}")
        self.geometry = geometry
        self.device = resolve_device(device)
        self.domain_shape = geometry.volume.shape
        self.range_shape = geometry.data_shape
        n_a, n_r, n_c = self.range_shape
        nz, ny, nx = self.domain_shape
        rays_per_angle = n_r * n_c
        self._angles_per_chunk = max(1, _POINTS_PER_CHUNK // (rays_per_angle * max(nx, ny)))
        self._grids: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def _chunk(self, start: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Sampling grid (1, 1, rays, steps, 3) and per-ray weights (rays,) for one angle chunk."""
        cached = self._grids.get(start)
        if cached is not None:
            return cached
        g = self.geometry
        stop = min(start + self._angles_per_chunk, g.num_angles)
        sub = g.with_angles(g.angles[start:stop])
        origins, directions = ray_bundle(sub)
        o = torch.from_numpy(origins.reshape(-1, 3)).to(self.device)
        d = torch.from_numpy(directions.reshape(-1, 3)).to(self.device)
        grid, weight = _sampling_grid(o, d, g)
        if self.device.type == "cuda" or len(self._grids) * grid.numel() < 50_000_000:
            self._grids[start] = (grid, weight)  # keep grids when they are small (or on GPU)
        return grid, weight

    def _check(self, x: torch.Tensor, shape: tuple[int, ...]) -> tuple[torch.Tensor, tuple]:
        if tuple(x.shape[x.ndim - 3 :]) != shape:
            raise ValueError(f"expected (..., {', '.join(map(str, shape))}), got {tuple(x.shape)}")
        batch = tuple(x.shape[: x.ndim - 3])
        return x.to(device=self.device, dtype=torch.float32).reshape(-1, *shape), batch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        vol, batch = self._check(x, self.domain_shape)
        b = vol.shape[0]
        n_a, n_r, n_c = self.range_shape
        inp = vol.unsqueeze(0)  # (1, b, nz, ny, nx): batch items as channels
        out = torch.empty((b, n_a, n_r * n_c), device=self.device)
        for start in range(0, n_a, self._angles_per_chunk):
            grid, weight = self._chunk(start)
            samples = F.grid_sample(
                inp, grid, mode="bilinear", padding_mode="zeros", align_corners=False
            )  # (1, b, 1, rays, steps)
            sums = samples[0, :, 0].sum(dim=-1) * weight  # (b, rays)
            stop = min(start + self._angles_per_chunk, n_a)
            out[:, start:stop] = sums.reshape(b, stop - start, n_r * n_c)
        return out.reshape(*batch, *self.range_shape)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        proj, batch = self._check(y, self.range_shape)
        b = proj.shape[0]
        n_a, n_r, n_c = self.range_shape
        vol = torch.zeros((1, b, *self.domain_shape), device=self.device)
        flat = proj.reshape(b, n_a, n_r * n_c)
        for start in range(0, n_a, self._angles_per_chunk):
            grid, weight = self._chunk(start)
            stop = min(start + self._angles_per_chunk, n_a)
            per_ray = flat[:, start:stop].reshape(b, -1) * weight  # (b, rays)
            grad_out = per_ray[None, :, None, :, None].expand(1, b, 1, *grid.shape[2:4])
            grad_in, _ = torch.ops.aten.grid_sampler_3d_backward(
                grad_out.contiguous(), vol, grid, 0, 0, False, [True, False]
            )
            vol += grad_in
        return vol[0].reshape(*batch, *self.domain_shape)


def _sampling_grid(
    o: torch.Tensor, d: torch.Tensor, geometry: Cone3D
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised grid_sample coordinates (align_corners=False) of the Joseph samples of each ray."""
    nz, ny, nx = geometry.volume.shape
    vz, vy, vx = geometry.volume.voxel_size
    steps = max(nx, ny)
    steep = d[:, 1].abs() >= d[:, 0].abs()  # (rays,)
    k = torch.arange(steps, device=o.device, dtype=o.dtype)
    # world coordinate of each sampled centre plane; indices past the grid get a plane far away
    y_planes = torch.where(k < ny, -(k - (ny - 1) / 2.0) * vy, torch.full_like(k, 1e9))
    x_planes = torch.where(k < nx, (k - (nx - 1) / 2.0) * vx, torch.full_like(k, 1e9))
    plane = torch.where(steep[:, None], y_planes[None, :], x_planes[None, :])
    o_dom = torch.where(steep, o[:, 1], o[:, 0])[:, None]
    d_dom = torch.where(steep, d[:, 1], d[:, 0])[:, None]
    t = (plane - o_dom) / d_dom  # (rays, steps)
    p = o[:, None, :] + t[..., None] * d[:, None, :]
    col = p[..., 0] / vx + (nx - 1) / 2.0
    row = -p[..., 1] / vy + (ny - 1) / 2.0
    sl = p[..., 2] / vz + (nz - 1) / 2.0
    kk = k[None, :].expand_as(col)
    # the dominant index is exactly the plane index (no interpolation leak across planes)
    row = torch.where(steep[:, None], torch.where(kk < ny, kk, torch.full_like(kk, -1e6)), row)
    col = torch.where(~steep[:, None], torch.where(kk < nx, kk, torch.full_like(kk, -1e6)), col)
    grid = torch.stack(
        [(2 * col + 1) / nx - 1, (2 * row + 1) / ny - 1, (2 * sl + 1) / nz - 1], dim=-1
    )
    vox = torch.where(steep, torch.full_like(d[:, 1], vy), torch.full_like(d[:, 0], vx))
    weight = vox / d_dom[:, 0].abs()
    return grid.float()[None, None], weight.float()
