"""Joseph (linear-interpolation) system matrices for arbitrary 2D rays, built vectorised in numpy.

Discretisation (the same as ASTRA's ``linear`` / ``line_fanflat`` kernels up to their details):
pixels are values at their centres (``VolumeGrid.x_centers`` / ``y_centers``), interpolated
linearly between neighbouring centres along the non-dominant axis and taken as zero outside the
grid. A ray whose direction is closer to the y axis (|d_y| >= |d_x|) is sampled where it crosses
each row's centre line y = y_i, with weight vy / |d_y| (the path length per row); otherwise where
it crosses each column's centre line x = x_j, with weight vx / |d_x|.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from algorithms.geometry import VolumeGrid

_CHUNK_ENTRIES = 8_000_000  # entries per build chunk: bounds the float64 temporaries


def _steep_entries(
    o: np.ndarray, d: np.ndarray, ray_ids: np.ndarray, grid: VolumeGrid
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entries of rays with |d_y| >= |d_x|: sample every row centre line, interpolate along x."""
    ny, nx = grid.shape
    vy, vx = grid.voxel_size
    y = grid.y_centers()  # (ny,)
    t = (y[None, :] - o[:, 1:2]) / d[:, 1:2]  # (R, ny)
    col = (o[:, 0:1] + t * d[:, 0:1]) / vx + (nx - 1) / 2.0
    c0 = np.floor(col)
    w1 = col - c0
    length = vy / np.abs(d[:, 1:2])
    c0i = c0.astype(np.int64)
    base = np.arange(ny, dtype=np.int64)[None, :] * nx
    pix = np.stack([base + c0i, base + c0i + 1], axis=-1)  # (R, ny, 2)
    val = np.stack([(1.0 - w1) * length, w1 * length], axis=-1)
    ok = np.stack([(c0i >= 0) & (c0i < nx), (c0i >= -1) & (c0i < nx - 1)], axis=-1)
    rows = np.broadcast_to(ray_ids[:, None, None], pix.shape)
    return rows[ok], pix[ok], val[ok]


def _flat_entries(
    o: np.ndarray, d: np.ndarray, ray_ids: np.ndarray, grid: VolumeGrid
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entries of rays with |d_x| > |d_y|: sample every column centre line, interpolate along y."""
    ny, nx = grid.shape
    vy, vx = grid.voxel_size
    x = grid.x_centers()
    t = (x[None, :] - o[:, 0:1]) / d[:, 0:1]  # (R, nx)
    row = -(o[:, 1:2] + t * d[:, 1:2]) / vy + (ny - 1) / 2.0
    r0 = np.floor(row)
    w1 = row - r0
    length = vx / np.abs(d[:, 0:1])
    r0i = r0.astype(np.int64)
    cols = np.arange(nx, dtype=np.int64)[None, :]
    pix = np.stack([r0i * nx + cols, (r0i + 1) * nx + cols], axis=-1)
    val = np.stack([(1.0 - w1) * length, w1 * length], axis=-1)
    ok = np.stack([(r0i >= 0) & (r0i < ny), (r0i >= -1) & (r0i < ny - 1)], axis=-1)
    rows = np.broadcast_to(ray_ids[:, None, None], pix.shape)
    return rows[ok], pix[ok], val[ok]


def joseph_matrix_2d(
    origins: np.ndarray, directions: np.ndarray, grid: VolumeGrid
) -> sp.csr_matrix:
    """Sparse (rays, ny * nx) float32 matrix of the Joseph projector for rays (..., 2) -> rays."""
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 2)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    n_rays = o.shape[0]
    ny, nx = grid.shape
    chunk = max(1, _CHUNK_ENTRIES // (2 * max(ny, nx)))
    steep = np.abs(d[:, 1]) >= np.abs(d[:, 0])
    rows_parts: list[np.ndarray] = []
    cols_parts: list[np.ndarray] = []
    vals_parts: list[np.ndarray] = []
    for start in range(0, n_rays, chunk):
        ids = np.arange(start, min(start + chunk, n_rays))
        for mask, builder in ((steep[ids], _steep_entries), (~steep[ids], _flat_entries)):
            sel = ids[mask]
            if sel.size == 0:
                continue
            r, c, v = builder(o[sel], d[sel], sel, grid)
            keep = v != 0.0
            rows_parts.append(r[keep].astype(np.int32))
            cols_parts.append(c[keep].astype(np.int32))
            vals_parts.append(v[keep].astype(np.float32))
    rows = np.concatenate(rows_parts) if rows_parts else np.zeros(0, np.int32)
    cols = np.concatenate(cols_parts) if cols_parts else np.zeros(0, np.int32)
    vals = np.concatenate(vals_parts) if vals_parts else np.zeros(0, np.float32)
    return sp.csr_matrix((vals, (rows, cols)), shape=(n_rays, ny * nx), dtype=np.float32)
