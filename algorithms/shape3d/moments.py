"""Centroid and second moments of an object straight from its parallel-beam projections."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from algorithms.geometry import Cone3D, Parallel3D

# Below this range of view directions the in-plane spread across the beam is poorly determined.
MIN_RANGE_DEG = 90.0


@dataclass(frozen=True)
class ObjectMoments:
    """Mass-weighted centroid (3,) and covariance (3, 3) of the attenuation, world units."""

    centroid: np.ndarray
    covariance: np.ndarray

    def least_spread_axis(self) -> np.ndarray:
        """Unit eigenvector of the smallest covariance eigenvalue (a flat ring's normal)."""
        _, vectors = np.linalg.eigh(self.covariance)
        return vectors[:, 0]


def angular_range_deg(geometry: Parallel3D) -> float:
    """Range covered by the view directions modulo 180°, i.e. 180° minus the largest gap."""
    ang = np.sort(np.mod(geometry.angles_array(), np.pi))
    if ang.size < 2:
        return 0.0
    gaps = np.diff(np.concatenate([ang, ang[:1] + np.pi]))
    return float(np.degrees(np.pi - gaps.max()))


def projection_moments(data: np.ndarray, geometry: Parallel3D) -> ObjectMoments | None:
    """Moments of mu(x) from line integrals; None if the views cannot determine them.

    A parallel view at angle t sees u = x cos t + y sin t (+ the axis offset) and v = z, so each
    view's first moments are linear in the centroid and its central second moments (uu, uv, vv)
    linear in the covariance; all views together are solved by least squares. Zero-mean noise
    averages out (the moments are linear in the data). Needs views over >= MIN_RANGE_DEG.
    """
    if not isinstance(geometry, Parallel3D) or angular_range_deg(geometry) < MIN_RANGE_DEG:
        return None
    p = np.asarray(data, dtype=np.float64)
    rows, cols = geometry.det_rows, geometry.det_cols
    row_sp, col_sp = geometry.det_spacing
    u = (np.arange(cols) - (cols - 1) / 2.0) * col_sp - geometry.axis_u()
    v = (np.arange(rows) - (rows - 1) / 2.0) * row_sp
    mass = p.sum(axis=(1, 2))
    if np.median(mass) <= 0:
        return None
    keep = mass > 0.5 * np.median(mass)  # drop empty or truncated views
    p, mass = p[keep], mass[keep]
    t = geometry.angles_array()[keep]
    c, s = np.cos(t), np.sin(t)
    pu, pv = p.sum(axis=1), p.sum(axis=2)  # marginals along v and along u
    mu_u, mu_v = pu @ u / mass, pv @ v / mass
    suu = pu @ u**2 / mass - mu_u**2
    svv = pv @ v**2 / mass - mu_v**2
    suv = np.einsum("arc,r,c->a", p, v, u) / mass - mu_u * mu_v
    zero, one = np.zeros_like(c), np.ones_like(c)
    # Centroid: mu_u = c mx + s my, mu_v = mz.
    a1 = np.concatenate([np.stack([c, s, zero], 1), np.stack([zero, zero, one], 1)])
    centroid = np.linalg.lstsq(a1, np.concatenate([mu_u, mu_v]), rcond=None)[0]
    # Covariance (xx, xy, yy, xz, yz, zz): suu = c^2 xx + 2cs xy + s^2 yy, suv = c xz + s yz, svv = zz.
    a2 = np.concatenate(
        [
            np.stack([c**2, 2 * c * s, s**2, zero, zero, zero], 1),
            np.stack([zero, zero, zero, c, s, zero], 1),
            np.stack([zero, zero, zero, zero, zero, one], 1),
        ]
    )
    xx, xy, yy, xz, yz, zz = np.linalg.lstsq(a2, np.concatenate([suu, suv, svv]), rcond=None)[0]
    cov = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    return ObjectMoments(centroid=centroid, covariance=cov)


def rotation_to(axis: np.ndarray) -> np.ndarray:
    """Proper rotation (3, 3) taking +z to the unit vector ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    z = np.array([0.0, 0.0, 1.0])
    cross, cos = np.cross(z, a), float(z @ a)
    if np.linalg.norm(cross) < 1e-12:
        return np.eye(3) if cos > 0 else np.diag([1.0, -1.0, -1.0])
    k = np.array([[0, -cross[2], cross[1]], [cross[2], 0, -cross[0]], [-cross[1], cross[0], 0]])
    return np.eye(3) + k + k @ k / (1.0 + cos)


def silhouette_radius(
    data: np.ndarray, geometry: Parallel3D | Cone3D, scale: float, level: float = 0.05
) -> float | None:
    """Radius (in units of ``scale``) of the ball whose projections span as far as the object's.

    Per view, the detector columns and rows where the projection exceeds ``level`` of that
    view's maximum; half their extent (at the rotation axis), the median over views, the larger
    of the column and row values. None for empty data.
    """
    row_sp, col_sp = geometry.det_spacing
    mag = geometry.magnification if isinstance(geometry, Cone3D) else 1.0
    halves_u, halves_v = [], []
    for view in np.asarray(data, dtype=np.float64):
        peak = float(view.max())
        if not peak > 0:
            continue
        rows, cols = np.nonzero(view > level * peak)
        halves_u.append(0.5 * (cols.max() - cols.min() + 1) * col_sp / mag)
        halves_v.append(0.5 * (rows.max() - rows.min() + 1) * row_sp / mag)
    if not halves_u:
        return None
    return float(max(np.median(halves_u), np.median(halves_v)) / scale)
