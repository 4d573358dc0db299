"""Exact ray casting of triangle meshes in float64 (numba): reference projections, voxelisation, inside tests.

This is deliberately independent of the differentiable projector (``projector.py``): it intersects
every 3D ray with every candidate triangle (Moller-Trumbore, double precision) and sums
``sign(n . d) * w * t``; with ``supersample`` > 1 it averages an s x s grid of rays per pixel,
approximating the pixel-area integral (the data generator of the benchmarks, so that the data
are not made with the projector that reconstructs them).
"""

from __future__ import annotations

import numba
import numpy as np

from algorithms.geometry import Cone3D, Parallel3D, VolumeGrid


def _frames(geometry: Parallel3D | Cone3D) -> np.ndarray:
    """Per angle (a, 5, 3): column axis, row axis, ray direction (parallel) or source, detector centre."""
    ang = geometry.angles_array()
    c, s = np.cos(ang), np.sin(ang)
    zero, one = np.zeros_like(c), np.ones_like(c)
    e_u = np.stack([c, s, zero], axis=1)
    e_v = np.stack([zero, zero, one], axis=1)
    if isinstance(geometry, Cone3D):
        b = np.stack([-s, c, zero], axis=1)  # from the source towards the detector
        source = -geometry.source_origin * b
        centre = geometry.origin_detector * b
        return np.stack([e_u, e_v, b, source, centre], axis=1)
    d = np.stack([s, -c, zero], axis=1)
    return np.stack([e_u, e_v, d, np.zeros_like(d), np.zeros_like(d)], axis=1)


@numba.njit(cache=True, fastmath=False)
def _ray_triangle(o, d, p0, p1, p2):  # noqa: ANN001, ANN202
    """Moller-Trumbore: (hit, t, sign(n . d)) for the ray o + t d, t unrestricted."""
    e1x, e1y, e1z = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
    e2x, e2y, e2z = p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2]
    px = d[1] * e2z - d[2] * e2y
    py = d[2] * e2x - d[0] * e2z
    pz = d[0] * e2y - d[1] * e2x
    det = e1x * px + e1y * py + e1z * pz
    if det == 0.0:
        return False, 0.0, 0.0
    inv = 1.0 / det
    tx, ty, tz = o[0] - p0[0], o[1] - p0[1], o[2] - p0[2]
    u = (tx * px + ty * py + tz * pz) * inv
    if u < 0.0 or u > 1.0:
        return False, 0.0, 0.0
    qx = ty * e1z - tz * e1y
    qy = tz * e1x - tx * e1z
    qz = tx * e1y - ty * e1x
    v = (d[0] * qx + d[1] * qy + d[2] * qz) * inv
    if v < 0.0 or u + v > 1.0:
        return False, 0.0, 0.0
    t = (e2x * qx + e2y * qy + e2z * qz) * inv
    # n = e1 x e2; n . d = -det for this formulation (p = d x e2, det = e1 . (d x e2)).
    return True, t, -1.0 if det > 0.0 else 1.0


@numba.njit(parallel=True, cache=True)
def _cast(  # noqa: ANN202
    vertices, faces, weights, frames, cone, rows, cols, row_sp, col_sp, axis_u, ss, out
):  # noqa: ANN001
    n_ang = frames.shape[0]
    nf = faces.shape[0]
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    for a in numba.prange(n_ang):
        e_u, e_v, d0 = frames[a, 0], frames[a, 1], frames[a, 2]
        src, centre = frames[a, 3], frames[a, 4]
        sdd = 0.0
        if cone:
            sdd = (centre[0] - src[0]) * d0[0] + (centre[1] - src[1]) * d0[1]
        o = np.empty(3)
        d = np.empty(3)
        for f in range(nf):
            w = weights[f]
            if w == 0.0:
                continue
            p0, p1, p2 = vertices[faces[f, 0]], vertices[faces[f, 1]], vertices[faces[f, 2]]
            cmin, cmax, rmin, rmax = 1e30, -1e30, 1e30, -1e30
            for p in (p0, p1, p2):
                uu = p[0] * e_u[0] + p[1] * e_u[1]
                vv = p[2]
                if cone:
                    axial = (p[0] - src[0]) * d0[0] + (p[1] - src[1]) * d0[1]
                    uu = uu * sdd / axial
                    vv = vv * sdd / axial
                cc = (uu + axis_u) / col_sp + (cols - 1) / 2.0
                rr = vv / row_sp + (rows - 1) / 2.0
                cmin, cmax = min(cmin, cc), max(cmax, cc)
                rmin, rmax = min(rmin, rr), max(rmax, rr)
            c_lo = max(0, int(np.floor(cmin - 0.5)))
            c_hi = min(cols - 1, int(np.ceil(cmax + 0.5)))
            r_lo = max(0, int(np.floor(rmin - 0.5)))
            r_hi = min(rows - 1, int(np.ceil(rmax + 0.5)))
            for r in range(r_lo, r_hi + 1):
                for c in range(c_lo, c_hi + 1):
                    acc = 0.0
                    for i in range(ss):
                        for j in range(ss):
                            uc = (c + sub[j] - (cols - 1) / 2.0) * col_sp - axis_u
                            vc = (r + sub[i] - (rows - 1) / 2.0) * row_sp
                            if cone:
                                for k in range(3):
                                    o[k] = src[k]
                                    d[k] = centre[k] + uc * e_u[k] + vc * e_v[k] - src[k]
                                nrm = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
                                for k in range(3):
                                    d[k] /= nrm
                            else:
                                for k in range(3):
                                    o[k] = uc * e_u[k] + vc * e_v[k]
                                    d[k] = d0[k]
                            hit, t, sg = _ray_triangle(o, d, p0, p1, p2)
                            if hit:
                                acc += sg * t
                    if acc != 0.0:
                        out[a, r, c] += w * acc / (ss * ss)


def raycast_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_weights: float | np.ndarray,
    geometry: Parallel3D | Cone3D,
    supersample: int = 1,
) -> np.ndarray:
    """Exact projections (angles, rows, cols) float64 of a closed mesh, ``supersample``^2 rays per pixel.

    ``face_weights`` is mu_inside - mu_outside per face (one value or one per face).
    """
    if not isinstance(geometry, Parallel3D | Cone3D):
        raise TypeError(f"ray casting needs a parallel3d or cone3d geometry, got {geometry!r}")
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    w = np.broadcast_to(np.asarray(face_weights, dtype=np.float64), (f.shape[0],)).copy()
    out = np.zeros(geometry.data_shape, dtype=np.float64)
    row_sp, col_sp = geometry.det_spacing
    _cast(
        v,
        f,
        w,
        _frames(geometry),
        isinstance(geometry, Cone3D),
        int(geometry.det_rows),
        int(geometry.det_cols),
        row_sp,
        col_sp,
        geometry.axis_u(),
        int(supersample),
        out,
    )
    return out


@numba.njit(cache=True)
def _winding_columns(vertices, faces, xs, ys, zs, delta):  # noqa: ANN001, ANN202
    """delta[k, i, j] += +1 where a +z ray through column (ys[i], xs[j]) enters, -1 where it exits."""
    nx, ny, nz = xs.shape[0], ys.shape[0], zs.shape[0]
    dx = xs[1] - xs[0] if nx > 1 else 1.0
    dy = ys[1] - ys[0] if ny > 1 else -1.0
    o = np.empty(3)
    d = np.array([0.0, 0.0, 1.0])
    for f in range(faces.shape[0]):
        p0, p1, p2 = vertices[faces[f, 0]], vertices[faces[f, 1]], vertices[faces[f, 2]]
        xmin = min(p0[0], p1[0], p2[0])
        xmax = max(p0[0], p1[0], p2[0])
        ymin = min(p0[1], p1[1], p2[1])
        ymax = max(p0[1], p1[1], p2[1])
        j_lo = max(0, int(np.floor((xmin - xs[0]) / dx)))
        j_hi = min(nx - 1, int(np.ceil((xmax - xs[0]) / dx)))
        # ys decreases with the row index (row 0 at +y).
        i_lo = max(0, int(np.floor((ys[0] - ymax) / -dy)))
        i_hi = min(ny - 1, int(np.ceil((ys[0] - ymin) / -dy)))
        for i in range(i_lo, i_hi + 1):
            for j in range(j_lo, j_hi + 1):
                o[0], o[1], o[2] = xs[j], ys[i], 0.0
                hit, t, sg = _ray_triangle(o, d, p0, p1, p2)
                if not hit:
                    continue
                # first voxel centre above the crossing
                k = (
                    int(np.ceil((t - zs[0]) / (zs[1] - zs[0])))
                    if nz > 1
                    else (0 if t < zs[0] else 1)
                )
                if k < 0:
                    k = 0
                if k < nz:
                    delta[k, i, j] += -sg  # entering along +z (n . d < 0) adds one


def voxelize(vertices: np.ndarray, faces: np.ndarray, grid: VolumeGrid) -> np.ndarray:
    """Inside mask (nz, ny, nx) of a closed mesh at the voxel centres of ``grid`` (winding > 0).

    Columns are shifted by a tiny irrational fraction of a voxel so that no column runs exactly
    through a mesh edge or vertex (which would count a crossing twice).
    """
    if grid.ndim != 3:
        raise ValueError("voxelize needs a 3D grid")
    vz, vy, vx = grid.voxel_size
    xs = grid.x_centers() + 1.2345e-7 * vx
    ys = grid.y_centers() + 2.3456e-7 * vy
    zs = grid.z_centers()
    delta = np.zeros(grid.shape, dtype=np.int32)
    _winding_columns(
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.int64),
        xs,
        ys,
        zs,
        delta,
    )
    return np.cumsum(delta, axis=0) > 0


@numba.njit(parallel=True, cache=True)
def _inside_points(points, vertices, faces, out):  # noqa: ANN001, ANN202
    d = np.array([0.31415926, 0.27182818, 0.91063094])  # a generic direction: no edge grazing
    d /= np.sqrt((d * d).sum())
    for p in numba.prange(points.shape[0]):
        o = points[p]
        crossings = 0.0
        for f in range(faces.shape[0]):
            hit, t, sg = _ray_triangle(
                o, d, vertices[faces[f, 0]], vertices[faces[f, 1]], vertices[faces[f, 2]]
            )
            if hit and t > 0.0:
                crossings += sg
        out[p] = crossings > 0.5  # exits minus entries after the point: +1 inside


def points_inside(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Bool (P,): which points lie inside the closed mesh (signed crossing count of one ray)."""
    out = np.zeros(len(points), dtype=np.bool_)
    if len(points) == 0 or len(faces) == 0:
        return out
    _inside_points(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.int64),
        out,
    )
    return out
