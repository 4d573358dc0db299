"""Joseph (linear-interpolation) system matrices for arbitrary 2D rays, built vectorised in numpy.

Discretisation (the same as ASTRA's ``linear`` kernel; ASTRA's fan-beam ``line_fanflat`` differs
in detail): pixels are values at their centres (``VolumeGrid.x_centers`` / ``y_centers``),
interpolated linearly between neighbouring centres along the non-dominant axis and taken as zero
outside the grid. A ray whose direction is closer to the y axis (|d_y| >= |d_x|) is sampled where
it crosses each row's centre line y = y_i, with weight vy / |d_y| (the path length per row);
otherwise where it crosses each column's centre line x = x_j, with weight vx / |d_x|.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from algorithms.geometry import VolumeGrid

_CHUNK_ENTRIES = 8_000_000  # candidate entries per build chunk: bounds the temporaries


def _fill(
    o: np.ndarray,
    d: np.ndarray,
    grid: VolumeGrid,
    along_y: bool,
    pix: np.ndarray,
    val: np.ndarray,
) -> None:
    """Write the 2 entries per plane of rays (o, d) into pix/val rows (zero weight = no entry).

    ``along_y``: sample the row centre lines and interpolate between columns; else the column
    centre lines, interpolating between rows. Along a ray the fractional index of the other axis
    is affine in the plane position: idx = alpha + beta * plane.
    """
    ny, nx = grid.shape
    vy, vx = grid.voxel_size
    if along_y:
        planes, dom, other, n_planes, n_other = grid.y_centers(), 1, 0, ny, nx
        scale, centre, v_dom = 1.0 / vx, (nx - 1) / 2.0, vy
    else:
        planes, dom, other, n_planes, n_other = grid.x_centers(), 0, 1, nx, ny
        scale, centre, v_dom = -1.0 / vy, (ny - 1) / 2.0, vx  # rows count downwards in y
    slope = d[:, other] / d[:, dom]
    alpha = (o[:, other] - o[:, dom] * slope) * scale + centre
    beta = slope * scale
    idx = alpha[:, None] + beta[:, None] * planes[None, :]  # (rays, planes), float64
    i0f = np.floor(idx)
    w1 = (idx - i0f).astype(np.float32)
    i0 = i0f.astype(np.int32)
    length = (v_dom / np.abs(d[:, dom])).astype(np.float32)[:, None]
    k = np.arange(n_planes, dtype=np.int32)[None, :]
    rays = o.shape[0]
    pv = pix[:, : 2 * n_planes].reshape(rays, n_planes, 2)
    vv = val[:, : 2 * n_planes].reshape(rays, n_planes, 2)
    if along_y:
        np.add(k * nx, i0, out=pv[..., 0])
        np.add(pv[..., 0], 1, out=pv[..., 1])
    else:
        np.add(i0 * nx, k, out=pv[..., 0])
        np.add(pv[..., 0], nx, out=pv[..., 1])
    w0 = (1.0 - w1) * length
    w1 *= length
    vv[..., 0] = np.where((i0 >= 0) & (i0 < n_other), w0, 0.0)
    vv[..., 1] = np.where((i0 >= -1) & (i0 < n_other - 1), w1, 0.0)


def joseph_matrix_2d(
    origins: np.ndarray, directions: np.ndarray, grid: VolumeGrid
) -> sp.csr_matrix:
    """Sparse (rays, ny * nx) float32 CSR matrix of the Joseph projector; rays (..., 2) flattened.

    Built straight in CSR order: every ray owns one row of 2 * max(ny, nx) candidate entries, the
    zero-weight ones (outside the grid) are dropped, and column indices are sorted per row.
    """
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 2)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    n_rays = o.shape[0]
    ny, nx = grid.shape
    width = 2 * max(nx, ny)
    chunk = max(1, _CHUNK_ENTRIES // width)
    steep = np.abs(d[:, 1]) >= np.abs(d[:, 0])
    counts = np.zeros(n_rays, np.int64)
    indices: list[np.ndarray] = []
    data: list[np.ndarray] = []
    for start in range(0, n_rays, chunk):
        stop = min(start + chunk, n_rays)
        pix = np.zeros((stop - start, width), np.int32)
        val = np.zeros((stop - start, width), np.float32)
        for mask, along_y in ((steep[start:stop], True), (~steep[start:stop], False)):
            ids = np.nonzero(mask)[0]
            if ids.size == stop - start:  # the whole chunk shares a dominant axis: no gather
                _fill(o[start:stop], d[start:stop], grid, along_y, pix, val)
            elif ids.size:
                p = np.zeros((ids.size, width), np.int32)
                v = np.zeros((ids.size, width), np.float32)
                _fill(o[start:stop][ids], d[start:stop][ids], grid, along_y, p, v)
                pix[ids], val[ids] = p, v
        keep = val != 0
        counts[start:stop] = keep.sum(axis=1)
        indices.append(pix[keep])
        data.append(val[keep])
    indptr = np.zeros(n_rays + 1, np.int64)
    np.cumsum(counts, out=indptr[1:])
    if indptr[-1] < 2**31 - 1:
        indptr = indptr.astype(np.int32)
    matrix = sp.csr_matrix(
        (np.concatenate(data), np.concatenate(indices), indptr), shape=(n_rays, ny * nx)
    )
    matrix.sort_indices()
    return matrix
