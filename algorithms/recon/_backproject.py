"""Pixel-driven backprojection with linear detector interpolation: numba on the CPU, torch on CUDA.

One kernel covers every geometry. For voxel centre (x, y[, z]) and angle theta, with
s = (sin t, -cos t) the ray direction and e_u = (cos t, sin t) the detector axis:

    U = (D - (x, y) . s) / D   for fan/cone (D = source-origin distance), U = 1 for parallel
    column = ((x, y) . e_u / U) * col_scale + col_offset,  row = (z / U) * row_scale + row_offset
    out += weight(U) * q[theta, row, column],  weight = 1 / U^2 (fan/cone) or 1 (parallel)

(q already carries the angular quadrature weights). Outside the detector q counts as zero; along
the rows (unfiltered) the first and last row hold their value up to the detector's edge, half a
pixel beyond their centres, as a row of pixels covers that band.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numba
import numpy as np
import torch
import torch.nn.functional as functional

# numba's default 'workqueue' threading layer aborts the process when two Python threads launch
# parallel kernels at once (e.g. two jobs in a threaded executor): serialise the launches
_KERNEL_LOCK = threading.Lock()


@dataclass(frozen=True)
class BackprojectionPlan:
    """Everything the kernel needs besides the filtered data."""

    cos: np.ndarray  # (angles,)
    sin: np.ndarray
    xs: np.ndarray  # voxel centre x per column
    ys: np.ndarray  # voxel centre y per row
    zs: np.ndarray  # voxel centre z per slice (3D) or an empty array (2D)
    col_scale: float
    col_offset: float
    row_scale: float = 1.0
    row_offset: float = 0.0
    source_origin: float = 0.0  # 0: parallel beam


@numba.njit(parallel=True, fastmath=True, cache=True)
def _bp2d(q, cos, sin, xs, ys, col_scale, col_offset, d_so, out):  # pragma: no cover - jitted
    n_angles, n_det = q.shape
    for iy in numba.prange(ys.shape[0]):
        y = ys[iy]
        for ix in range(xs.shape[0]):
            x = xs[ix]
            acc = 0.0
            for a in range(n_angles):
                across = x * cos[a] + y * sin[a]
                w = 1.0
                if d_so > 0.0:
                    big_u = (d_so - (x * sin[a] - y * cos[a])) / d_so
                    across = across / big_u
                    w = 1.0 / (big_u * big_u)
                c = across * col_scale + col_offset
                j = int(np.floor(c))
                f = c - j
                if 0 <= j < n_det - 1:
                    acc += w * (q[a, j] * (1.0 - f) + q[a, j + 1] * f)
                elif j == -1:
                    acc += w * q[a, 0] * f
                elif j == n_det - 1:
                    acc += w * q[a, j] * (1.0 - f)
            out[iy, ix] = acc


@numba.njit(parallel=True, fastmath=True, cache=True)
def _bp3d(
    q, cos, sin, xs, ys, zs, col_scale, col_offset, row_scale, row_offset, d_so, out
):  # pragma: no cover - jitted
    n_angles, n_rows, n_cols = q.shape
    nz, ny, nx = zs.shape[0], ys.shape[0], xs.shape[0]
    for flat in numba.prange(nz * ny):
        iz = flat // ny
        iy = flat % ny
        z, y = zs[iz], ys[iy]
        for ix in range(nx):
            x = xs[ix]
            acc = 0.0
            for a in range(n_angles):
                across = x * cos[a] + y * sin[a]
                height = z
                w = 1.0
                if d_so > 0.0:
                    big_u = (d_so - (x * sin[a] - y * cos[a])) / d_so
                    across = across / big_u
                    height = z / big_u
                    w = 1.0 / (big_u * big_u)
                c = across * col_scale + col_offset
                r = height * row_scale + row_offset
                # an edge row covers half a pixel beyond its centre: clamp there, zero beyond
                if r < -0.5 or r > n_rows - 0.5:
                    continue
                r = min(max(r, 0.0), n_rows - 1.0)
                j = int(np.floor(c))
                i = int(np.floor(r))
                fc = c - j
                fr = r - i
                if j < -1 or j >= n_cols or i < -1 or i >= n_rows:
                    continue
                v = 0.0
                for di in range(2):
                    ii = i + di
                    if ii < 0 or ii >= n_rows:
                        continue
                    wr = fr if di == 1 else 1.0 - fr
                    for dj in range(2):
                        jj = j + dj
                        if jj < 0 or jj >= n_cols:
                            continue
                        wc = fc if dj == 1 else 1.0 - fc
                        v += wr * wc * q[a, ii, jj]
                acc += w * v
            out[iz, iy, ix] = acc


def backproject(q: torch.Tensor, plan: BackprojectionPlan) -> torch.Tensor:
    """Backproject filtered, quadrature-weighted data q (angles, [rows,] cols) into the volume."""
    if q.device.type == "cpu":
        return _backproject_numba(q, plan)
    return _backproject_torch(q, plan)


def _backproject_numba(q: torch.Tensor, plan: BackprojectionPlan) -> torch.Tensor:
    qa = np.ascontiguousarray(q.detach().numpy(), dtype=np.float32)
    args = [a.astype(np.float32) for a in (plan.cos, plan.sin, plan.xs, plan.ys)]
    with _KERNEL_LOCK:
        return _run_kernel(qa, args, plan)


def _run_kernel(qa: np.ndarray, args: list[np.ndarray], plan: BackprojectionPlan) -> torch.Tensor:
    if qa.ndim == 2:
        out = np.zeros((plan.ys.size, plan.xs.size), dtype=np.float32)
        _bp2d(qa, *args, plan.col_scale, plan.col_offset, plan.source_origin, out)  # type: ignore[call-arg]
    else:
        out = np.zeros((plan.zs.size, plan.ys.size, plan.xs.size), dtype=np.float32)
        zs = plan.zs.astype(np.float32)
        _bp3d(  # type: ignore[call-arg]
            qa,
            *args,
            zs,
            plan.col_scale,
            plan.col_offset,
            plan.row_scale,
            plan.row_offset,
            plan.source_origin,
            out,
        )
    return torch.from_numpy(out)


def _backproject_torch(q: torch.Tensor, plan: BackprojectionPlan) -> torch.Tensor:
    """The same sums with grid_sample, one angle at a time (for CUDA tensors)."""
    dev = q.device

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=torch.float32, device=dev)

    ys, xs = torch.meshgrid(t(plan.ys), t(plan.xs), indexing="ij")
    three_d = q.ndim == 3
    image = q if three_d else q[:, None, :]  # (angles, rows, cols)
    n_rows, n_cols = image.shape[1], image.shape[2]
    zs = t(plan.zs)[:, None, None] if three_d else torch.zeros(1, 1, 1, device=dev)
    out = torch.zeros((zs.shape[0], *xs.shape), device=dev)
    for a in range(q.shape[0]):
        c, s = float(plan.cos[a]), float(plan.sin[a])
        across = xs * c + ys * s
        big_u = (
            (plan.source_origin - (xs * s - ys * c)) / plan.source_origin
            if plan.source_origin > 0
            else torch.ones_like(xs)
        )
        cols = (across / big_u) * plan.col_scale + plan.col_offset
        rows = (zs / big_u[None]) * plan.row_scale + plan.row_offset if three_d else zs * 0
        # as the CPU kernel: an edge row reaches half a pixel beyond its centre, then zeros
        inside = (rows >= -0.5) & (rows <= n_rows - 0.5)
        rows = torch.where(inside, rows.clamp(0.0, n_rows - 1.0), torch.full_like(rows, -3.0))
        gx = cols[None].expand_as(out) * (2.0 / max(n_cols - 1, 1)) - 1.0
        gy = (
            rows.expand_as(out) * (2.0 / max(n_rows - 1, 1)) - 1.0
            if n_rows > 1
            else rows.expand_as(out)
        )
        grid = torch.stack([gx, gy], dim=-1).reshape(1, 1, -1, 2)
        vals = functional.grid_sample(
            image[a][None, None], grid, mode="bilinear", padding_mode="zeros", align_corners=True
        ).reshape(out.shape)
        out += vals / big_u[None] ** 2
    return out if three_d else out[0]
