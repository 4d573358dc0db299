"""World-space rays of every detector pixel of a geometry (ASTRA's frame, see ``geometry``).

``ray_bundle(geometry)`` returns ``(origins, directions)``, float64 arrays of shape
``(*data_shape, ndim)``: one ray per detector pixel, ``directions`` of unit length.

- parallel: the origin is the point of the ray closest to the rotation axis, the direction is
  (sin t, -cos t[, 0]).
- fan / cone: the origin is the source at ``source_origin * (sin t, -cos t[, 0])`` and the
  direction points from the source to the detector pixel. The detector centre sits at
  ``-origin_detector * (sin t, -cos t[, 0])``.

In every geometry the detector column axis is e_u = (cos t, sin t[, 0]) and the ray of detector
column j hits the detector at u_j - axis_u along e_u, where u_j = (j - (n - 1)/2) * spacing and
axis_u = center_offset * spacing: so the rotation axis projects onto u = axis_u (a positive
``center_offset`` moves the axis towards increasing column index). In 3D, detector row r sits at
height v_r = (r - (rows - 1)/2) * row_spacing (no flip).
"""

from __future__ import annotations

import numpy as np

from algorithms.geometry import Cone3D, Fan2D, Geometry, Parallel2D, Parallel3D, VolumeGrid


def source_positions(geometry: Fan2D | Cone3D) -> np.ndarray:
    """Source position per angle, float64, shape (angles, ndim)."""
    t = geometry.angles_array()
    pos = np.stack([np.sin(t), -np.cos(t)], axis=-1) * geometry.source_origin
    if geometry.ndim == 3:
        pos = np.concatenate([pos, np.zeros_like(pos[:, :1])], axis=-1)
    return pos


def detector_frames(geometry: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """(ray direction s, column axis e_u) per angle, each float64 of shape (angles, 2)."""
    t = geometry.angles_array()
    ray = np.stack([np.sin(t), -np.cos(t)], axis=-1)
    e_u = np.stack([np.cos(t), np.sin(t)], axis=-1)
    return ray, e_u


def ray_bundle(
    geometry: Geometry, subpixel: tuple[float, float] = (0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """Origins and unit directions of all rays, each of shape (*geometry.data_shape, ndim).

    ``subpixel`` = (column, row) offset of every ray from its pixel centre, in pixels (each in
    (-0.5, 0.5); the row offset only in 3D): the rays of detector supersampling.
    """
    ray, e_u = detector_frames(geometry)  # (A, 2)
    if isinstance(geometry, Parallel2D | Fan2D):
        u = geometry.det_centers() + subpixel[0] * geometry.det_spacing - geometry.axis_u()
    else:
        u = geometry.det_col_centers() + subpixel[0] * geometry.det_spacing[1] - geometry.axis_u()
    if isinstance(geometry, Parallel2D):
        origins = u[None, :, None] * e_u[:, None, :]
        directions = np.broadcast_to(ray[:, None, :], origins.shape).copy()
        return origins, directions
    if isinstance(geometry, Fan2D):
        src = source_positions(geometry)  # (A, 2)
        det = -geometry.origin_detector * ray[:, None, :] + u[None, :, None] * e_u[:, None, :]
        origins = np.broadcast_to(src[:, None, :], det.shape).copy()
        return origins, _unit(det - origins)
    v = geometry.det_row_centers() + subpixel[1] * geometry.det_spacing[0]  # (R,)
    n_a, n_r, n_c = geometry.data_shape
    e_u3 = np.concatenate([e_u, np.zeros((n_a, 1))], axis=-1)  # (A, 3)
    ray3 = np.concatenate([ray, np.zeros((n_a, 1))], axis=-1)
    e_v = np.array([0.0, 0.0, 1.0])
    # pixel offsets on the detector plane, (A, R, C, 3)
    on_plane = u[None, None, :, None] * e_u3[:, None, None, :] + v[None, :, None, None] * e_v
    if isinstance(geometry, Parallel3D):
        directions = np.broadcast_to(ray3[:, None, None, :], on_plane.shape).copy()
        return on_plane, directions
    assert isinstance(geometry, Cone3D)
    src = source_positions(geometry)  # (A, 3)
    det = -geometry.origin_detector * ray3[:, None, None, :] + on_plane
    origins = np.broadcast_to(src[:, None, None, :], det.shape).copy()
    return origins, _unit(det - origins)


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def volume_intersection(
    origins: np.ndarray, directions: np.ndarray, grid: VolumeGrid
) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameters (t_enter, t_exit) where ``origins + t * directions`` is inside the grid's
    box (its outer voxel faces), each shaped ``origins.shape[:-1]``; rays that miss it get
    t_enter > t_exit (slab method). Useful to sample points along rays inside the volume."""
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    nd = grid.ndim
    if o.shape[-1] != nd or d.shape != o.shape:
        raise ValueError(f"rays of shape {o.shape} / {d.shape} do not fit a {nd}D grid")
    # half extents per world axis x, y[, z] (the grid stores sizes in array order)
    half = np.array([n * v / 2.0 for n, v in zip(grid.shape, grid.voxel_size, strict=True)])[::-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d
        t2 = (half - o) / d
    lo = np.where(d == 0, np.where(np.abs(o) <= half, -np.inf, np.inf), np.minimum(t1, t2))
    hi = np.where(d == 0, np.where(np.abs(o) <= half, np.inf, -np.inf), np.maximum(t1, t2))
    return lo.max(axis=-1), hi.min(axis=-1)
