"""Analytic primitives (ellipse, ellipsoid, polygon) with exact line integrals and supersampled rasters.

Shapes are additive: a phantom is a sequence of shapes and its attenuation at a point is the sum of
the ``value`` of every shape containing it (so holes are shapes with negative values). Coordinates
are world coordinates of ``algorithms.geometry`` (x right, y up, z along slices).

``line_integrals`` integrates along the whole (infinite) line through ``origin`` with direction
``direction``; directions need not be unit vectors (they are normalised), lengths are world units.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from algorithms.geometry import VolumeGrid


@dataclass(frozen=True)
class Ellipse:
    """2D ellipse: ``center`` (x, y), semi-axes ``axes`` (a, b), ``a`` turned ``angle_deg`` CCW from x."""

    center: tuple[float, float]
    axes: tuple[float, float]
    angle_deg: float = 0.0
    value: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _floats(self.center, 2, "Ellipse.center"))
        object.__setattr__(self, "axes", _floats(self.axes, 2, "Ellipse.axes"))
        if min(self.axes) <= 0:
            raise ValueError(f"Ellipse.axes must be positive, got {self.axes}")

    ndim = 2

    def _frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.deg2rad(self.angle_deg)
        rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])  # columns: shape axes
        return np.asarray(self.center), rot, np.asarray(self.axes)


@dataclass(frozen=True)
class Ellipsoid:
    """3D ellipsoid: ``center`` (x, y, z), semi-axes ``axes`` and ``rotation``.

    ``rotation`` is a 3x3 matrix whose columns are the directions of the three semi-axes, or three
    Euler angles in degrees (z-y-x: about z, then y, then x; R = Rz @ Ry @ Rx). Stored as a matrix.
    """

    center: tuple[float, float, float]
    axes: tuple[float, float, float]
    rotation: tuple[tuple[float, ...], ...] | tuple[float, float, float] = (0.0, 0.0, 0.0)
    value: float = 1.0

    ndim = 3

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _floats(self.center, 3, "Ellipsoid.center"))
        object.__setattr__(self, "axes", _floats(self.axes, 3, "Ellipsoid.axes"))
        if min(self.axes) <= 0:
            raise ValueError(f"Ellipsoid.axes must be positive, got {self.axes}")
        rot = np.asarray(self.rotation, dtype=np.float64)
        if rot.shape == (3,):
            rot = _euler_zyx(*np.deg2rad(rot))
        elif rot.shape != (3, 3):
            raise ValueError("Ellipsoid.rotation must be a 3x3 matrix or 3 Euler angles (degrees)")
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6):
            raise ValueError("Ellipsoid.rotation must be orthonormal")
        object.__setattr__(self, "rotation", tuple(tuple(float(v) for v in row) for row in rot))

    def _frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.asarray(self.center), np.asarray(self.rotation), np.asarray(self.axes)


@dataclass(frozen=True)
class Polygon:
    """2D simple polygon (convex or not) with ``vertices`` (k, 2); clockwise input is reoriented CCW."""

    vertices: tuple[tuple[float, float], ...]
    value: float = 1.0

    ndim = 2

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
            raise ValueError(f"Polygon.vertices must be (k >= 3, 2), got shape {v.shape}")
        area2 = np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
        if abs(area2) == 0:
            raise ValueError("Polygon.vertices enclose no area")
        if area2 < 0:
            v = v[::-1]
        object.__setattr__(self, "vertices", tuple((float(a), float(b)) for a, b in v))

    @property
    def area(self) -> float:
        v = np.asarray(self.vertices)
        return float(0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))


Shape = Ellipse | Ellipsoid | Polygon


def _floats(values: Sequence[float], n: int, name: str) -> tuple:
    out = tuple(float(v) for v in values)
    if len(out) != n or not all(np.isfinite(out)):
        raise ValueError(f"{name} needs {n} finite numbers, got {values!r}")
    return out


def _euler_zyx(az: float, ay: float, ax: float) -> np.ndarray:
    cz, sz, cy, sy, cx, sx = np.cos(az), np.sin(az), np.cos(ay), np.sin(ay), np.cos(ax), np.sin(ax)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return rz @ ry @ rx


def _as_list(shapes: Shape | Iterable[Shape]) -> list[Shape]:
    if isinstance(shapes, Ellipse | Ellipsoid | Polygon):
        return [shapes]
    return list(shapes)


def _quadric_terms(
    shape: Ellipse | Ellipsoid, origins: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """a, b, c of |o' + t d'|^2 = 1 in the shape's unit-sphere frame: a t^2 + 2 b t + c = 0."""
    center, rot, axes = shape._frame()
    o = ((origins - center) @ rot) / axes
    d = (directions @ rot) / axes
    a = np.einsum("...i,...i->...", d, d)
    b = np.einsum("...i,...i->...", o, d)
    c = np.einsum("...i,...i->...", o, o) - 1.0
    return a, b, c


def _check_rays(
    shapes: list[Shape], origins: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    if o.shape != d.shape or o.shape[-1] not in (2, 3):
        raise ValueError(f"origins {o.shape} and directions {d.shape} must agree, last axis 2 or 3")
    for s in shapes:
        if s.ndim != o.shape[-1]:
            raise ValueError(f"{type(s).__name__} is {s.ndim}D but the rays are {o.shape[-1]}D")
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("directions must be non-zero")
    return o, d / norm


def line_integrals(
    shapes: Shape | Iterable[Shape], origins: np.ndarray, directions: np.ndarray
) -> np.ndarray:
    """Exact integral of the phantom along each line, float64 of shape ``origins.shape[:-1]``."""
    shape_list = _as_list(shapes)
    o, d = _check_rays(shape_list, origins, directions)
    total = np.zeros(o.shape[:-1])
    for s in shape_list:
        if isinstance(s, Polygon):
            total += s.value * _polygon_chord(s, o, d)
        else:
            a, b, c = _quadric_terms(s, o, d)
            disc = np.clip(b * b - a * c, 0.0, None)
            # the roots differ by 2 sqrt(disc) / a in t, and |d| = 1, so that is the chord length
            total += s.value * 2.0 * np.sqrt(disc) / a
    return total


def _polygon_chord(poly: Polygon, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Length of the line inside a simple CCW polygon: sum of exit t minus sum of entry t."""
    v = np.asarray(poly.vertices)
    chord = np.zeros(o.shape[:-1])
    for p, q in zip(v, np.roll(v, -1, axis=0), strict=True):
        e = q - p
        denom = d[..., 0] * e[1] - d[..., 1] * e[0]  # cross(d, e): > 0 when leaving a CCW polygon
        with np.errstate(divide="ignore", invalid="ignore"):
            w = p - o
            t = (w[..., 0] * e[1] - w[..., 1] * e[0]) / denom
            s = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / denom
        t = np.where(denom != 0, t, 0.0)
        # half-open edge parameter [0, 1) so a line through a vertex is counted once
        hit = (denom != 0) & (s >= 0) & (s < 1)
        chord += np.where(hit, np.sign(denom) * t, 0.0)
    return np.abs(chord)


def tangent_distance(
    shapes: Shape | Iterable[Shape], origins: np.ndarray, directions: np.ndarray
) -> np.ndarray:
    """Per ray, the smallest distance (world units, approximate) between the line and a tangent of
    any shape's boundary: small values mark rays that graze an edge. Polygons: distance from the
    line to the nearest vertex (where chord lengths have kinks)."""
    shape_list = _as_list(shapes)
    o, d = _check_rays(shape_list, origins, directions)
    best = np.full(o.shape[:-1], np.inf)
    for s in shape_list:
        if isinstance(s, Polygon):
            for p in np.asarray(s.vertices):
                w = p - o
                best = np.minimum(best, np.abs(w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]))
            continue
        a, b, c = _quadric_terms(s, o, d)
        # distance of the line from the centre in the unit-sphere frame, minus 1, times the
        # smallest semi-axis: a lower bound of the world distance from tangency
        rho = np.sqrt(np.clip(c + 1.0 - b * b / a, 0.0, None))
        best = np.minimum(best, np.abs(rho - 1.0) * min(s.axes))
    return best


def contains(shapes: Shape | Iterable[Shape], points: np.ndarray) -> np.ndarray:
    """Phantom value at ``points`` (..., ndim), float64 of shape ``points.shape[:-1]``."""
    pts = np.asarray(points, dtype=np.float64)
    out = np.zeros(pts.shape[:-1])
    for s in _as_list(shapes):
        if s.ndim != pts.shape[-1]:
            raise ValueError(f"{type(s).__name__} is {s.ndim}D but the points are {pts.shape[-1]}D")
        if isinstance(s, Polygon):
            out += s.value * _inside_polygon(np.asarray(s.vertices), pts)
        else:
            center, rot, axes = s._frame()
            local = ((pts - center) @ rot) / axes
            out += s.value * (np.einsum("...i,...i->...", local, local) <= 1.0)
    return out


def _inside_polygon(v: np.ndarray, pts: np.ndarray) -> np.ndarray:
    x, y = pts[..., 0], pts[..., 1]
    inside = np.zeros(pts.shape[:-1], dtype=bool)
    for p, q in zip(v, np.roll(v, -1, axis=0), strict=True):
        crosses = (p[1] > y) != (q[1] > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = p[0] + (y - p[1]) * (q[0] - p[0]) / (q[1] - p[1])
        inside ^= crosses & (x < x_at)
    return inside


def _bounding_box(s: Shape) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(s, Polygon):
        v = np.asarray(s.vertices)
        return v.min(axis=0), v.max(axis=0)
    center, rot, axes = s._frame()
    half = np.sqrt(((rot * axes) ** 2).sum(axis=1))  # extent of a rotated ellipse/ellipsoid
    return center - half, center + half


def rasterize(
    shapes: Shape | Iterable[Shape], grid: VolumeGrid, supersample: int = 4
) -> np.ndarray:
    """The phantom on ``grid`` (float32, (ny, nx) or (nz, ny, nx)): each voxel is the mean of
    ``supersample`` ^ ndim point samples on a regular sub-grid, approximating the area fraction."""
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    shape_list = _as_list(shapes)
    nd = grid.ndim
    out = np.zeros(grid.shape, dtype=np.float64)
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5  # offsets in voxel units
    # world coordinate per axis (array order z, y, x) and its sign relative to the index
    centers = [grid.x_centers(), grid.y_centers()]
    signs = [1.0, -1.0]
    if nd == 3:
        centers.append(grid.z_centers())
        signs.append(1.0)
    sizes = list(grid.voxel_size[::-1])  # x, y[, z]
    for s in shape_list:
        if s.ndim != nd:
            raise ValueError(f"{type(s).__name__} is {s.ndim}D but the grid is {nd}D")
        lo, hi = _bounding_box(s)
        index_ranges = []
        for k in range(nd):  # world axis k: x, y, z
            c, h = centers[k], sizes[k] / 2
            sel = np.nonzero((c + h >= lo[k]) & (c - h <= hi[k]))[0]
            index_ranges.append(sel)
        if any(len(r) == 0 for r in index_ranges):
            continue
        # chunk along the slowest array axis to bound memory
        slow = nd - 1  # world axis stored first in the array (y in 2D, z in 3D)
        per_slab = np.prod([len(r) for r in index_ranges]) // len(index_ranges[slow])
        chunk = max(1, int(4_000_000 // (per_slab * supersample**nd)))
        for start in range(0, len(index_ranges[slow]), chunk):
            ranges = list(index_ranges)
            ranges[slow] = index_ranges[slow][start : start + chunk]
            axes_world = [
                (centers[k][ranges[k]][:, None] + signs[k] * sub[None, :] * sizes[k]).ravel()
                for k in range(nd)
            ]
            mesh = np.meshgrid(*axes_world[::-1], indexing="ij")  # array order (z,) y, x
            pts = np.stack(mesh[::-1], axis=-1)  # (..., ndim) as x, y[, z]
            vals = contains([s], pts)
            for k in range(nd):  # average the sub-samples of each voxel
                axis = nd - 1 - k
                shp = list(vals.shape)
                shp[axis : axis + 1] = [len(ranges[k]), supersample]
                vals = vals.reshape(shp).mean(axis=axis + 1)
            out[np.ix_(*[ranges[k] for k in range(nd)][::-1])] += vals
    return out.astype(np.float32)
