"""Forward projection of an ALM from its interface edges (paper A Algorithm 1), parallel and fan beam.

Every ray is a line o + t r (unit r); an edge a -> b crossing the ray adds sign(s_b - s_a) * t
(times the frame's handedness) to the sinogram of the label on its left and subtracts it from the
label on its right: a closed region is entered and left an even number of times, so the signed
sum of crossing distances is its chord length. Bins are point samples at detector pixel centres
(the half-open interval [min(s_a, s_b), max) so a shared vertex counts once). All lengths in pixel
units of the volume grid; ``DetectorModel.from_geometry`` converts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp

from algorithms.geometry import Fan2D, Parallel2D

PARALLEL, FAN = 0, 1


@dataclass(frozen=True)
class DetectorModel:
    """Per-angle frame in pixel units: detector axis ``e_u`` (A, 2), ray direction ``ray`` (A, 2)
    (parallel) or central ray direction (fan), ``source`` (A, 2) (fan), ``distance`` source to
    detector (fan), ``axis_u`` where the rotation axis lands, bin centres ``u0 + i * du``."""

    kind: int
    e_u: np.ndarray
    ray: np.ndarray
    source: np.ndarray
    distance: float
    axis_u: float
    u0: float
    du: float
    n_det: int

    @property
    def n_angles(self) -> int:
        return len(self.e_u)

    def kernel_args(
        self,
    ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, float, float, float, float, int]:
        """The frame as the leading positional arguments of the numba kernels (same order)."""
        return (
            self.kind,
            self.e_u,
            self.ray,
            self.source,
            self.distance,
            self.axis_u,
            self.u0,
            self.du,
            self.n_det,
        )

    @property
    def shape(self) -> tuple[int, int]:
        return (self.n_angles, self.n_det)

    @staticmethod
    def from_geometry(geometry: Parallel2D | Fan2D) -> DetectorModel:
        """ASTRA's frame (contract §1): parallel rays along (sin t, -cos t), detector axis
        (cos t, sin t); fan source at (sin t, -cos t) * DSO, rays towards the opposite side."""
        vs = geometry.volume.voxel_size
        if abs(vs[0] - vs[1]) > 1e-9 * vs[0]:
            raise ValueError(f"DALM needs square pixels, got voxel_size {vs}")
        pixel = vs[0]
        theta = geometry.angles_array()
        e_u = np.stack([np.cos(theta), np.sin(theta)], axis=1)
        n = int(geometry.det_count)
        du = geometry.det_spacing / pixel
        u0 = -(n - 1) / 2.0 * du
        axis_u = geometry.center_offset * du
        if isinstance(geometry, Fan2D):
            back = np.stack([np.sin(theta), -np.cos(theta)], axis=1)
            source = back * (geometry.source_origin / pixel)
            distance = (geometry.source_origin + geometry.origin_detector) / pixel
            return DetectorModel(FAN, e_u, -back, source, distance, axis_u, u0, du, n)
        if not isinstance(geometry, Parallel2D):
            raise TypeError(f"DALM is 2D: parallel2d or fan2d, got {type(geometry).__name__}")
        ray = np.stack([np.sin(theta), -np.cos(theta)], axis=1)
        return DetectorModel(PARALLEL, e_u, ray, np.zeros_like(ray), 0.0, axis_u, u0, du, n)

    def project_points(self, points: np.ndarray) -> np.ndarray:
        """Continuous detector coordinate of each point for each angle, shape (A, P)."""
        # The point kernel takes the frame without the bin layout (u0, du, n_det).
        return _project_points(
            *self.kernel_args()[:6], np.ascontiguousarray(points, dtype=np.float64)
        )


@numba.njit(cache=True)
def _project_points(kind, e_u, ray, source, distance, axis_u, points):  # noqa: ANN001
    n_ang = e_u.shape[0]
    out = np.empty((n_ang, points.shape[0]))
    for k in range(n_ang):
        for p in range(points.shape[0]):
            x = points[p, 0]
            y = points[p, 1]
            if kind == PARALLEL:
                out[k, p] = x * e_u[k, 0] + y * e_u[k, 1] + axis_u
            else:
                wx = x - source[k, 0]
                wy = y - source[k, 1]
                along = wx * ray[k, 0] + wy * ray[k, 1]
                out[k, p] = axis_u + distance * (wx * e_u[k, 0] + wy * e_u[k, 1]) / along
    return out


@numba.njit(cache=True)
def _ray(kind, e_u, ray, source, distance, axis_u, k, u):  # noqa: ANN001
    """Origin and unit direction of the ray through detector coordinate u at angle k."""
    if kind == PARALLEL:
        return (u - axis_u) * e_u[k, 0], (u - axis_u) * e_u[k, 1], ray[k, 0], ray[k, 1]
    rx = distance * ray[k, 0] + (u - axis_u) * e_u[k, 0]
    ry = distance * ray[k, 1] + (u - axis_u) * e_u[k, 1]
    norm = np.sqrt(rx * rx + ry * ry)
    return source[k, 0], source[k, 1], rx / norm, ry / norm


@numba.njit(cache=True)
def _edge_kernel(
    kind,
    e_u,
    ray,
    source,
    distance,
    axis_u,
    u0,
    du,
    n_det,
    vertices,
    edges,
    left,
    right,
    weights_left,
    weights_right,
    out,
):  # noqa: ANN001
    """Scatter every edge's signed crossing distance into out[column, angle, bin].

    ``left``/``right`` are the output columns of the labels on either side (-1 = dropped)."""
    n_ang = e_u.shape[0]
    # handedness of (detector axis, ray direction): chord = -hand * sum sign(ds) * t
    hand = e_u[0, 0] * ray[0, 1] - e_u[0, 1] * ray[0, 0]
    sgn_frame = -1.0 if hand > 0 else 1.0
    for e in range(edges.shape[0]):
        a = edges[e, 0]
        b = edges[e, 1]
        ax = vertices[a, 0]
        ay = vertices[a, 1]
        bx = vertices[b, 0]
        by = vertices[b, 1]
        ex = bx - ax
        ey = by - ay
        for k in range(n_ang):
            if kind == PARALLEL:
                sa = ax * e_u[k, 0] + ay * e_u[k, 1] + axis_u
                sb = bx * e_u[k, 0] + by * e_u[k, 1] + axis_u
            else:
                wx = ax - source[k, 0]
                wy = ay - source[k, 1]
                sa = axis_u + distance * (wx * e_u[k, 0] + wy * e_u[k, 1]) / (
                    wx * ray[k, 0] + wy * ray[k, 1]
                )
                wx = bx - source[k, 0]
                wy = by - source[k, 1]
                sb = axis_u + distance * (wx * e_u[k, 0] + wy * e_u[k, 1]) / (
                    wx * ray[k, 0] + wy * ray[k, 1]
                )
            if sa == sb:
                continue
            sign = sgn_frame if sb > sa else -sgn_frame
            lo = min(sa, sb)
            hi = max(sa, sb)
            i0 = max(0, int(np.ceil((lo - u0) / du)))
            i1 = min(n_det - 1, int(np.ceil((hi - u0) / du)) - 1)
            for i in range(i0, i1 + 1):
                u = u0 + i * du
                ox, oy, rx, ry = _ray(kind, e_u, ray, source, distance, axis_u, k, u)
                denom = rx * ey - ry * ex
                if denom == 0.0:
                    continue
                # o + t r = a + w (b - a)  ->  t = cross(a - o, b - a) / cross(r, b - a)
                t = ((ax - ox) * ey - (ay - oy) * ex) / denom
                val = sign * t
                if left[e] >= 0:
                    out[left[e], k, i] += weights_left[e] * val
                if right[e] >= 0:
                    out[right[e], k, i] -= weights_right[e] * val


def project_label_sinograms(
    alm_vertices: np.ndarray,
    edges: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    n_labels: int,
    det: DetectorModel,
) -> np.ndarray:
    """Per-label sinograms p_m (M, A, n_det) from interface edges (paper A eq. 1, Algorithm 1)."""
    out = np.zeros((n_labels, det.n_angles, det.n_det))
    ones = np.ones(len(edges))
    _edge_kernel(
        *det.kernel_args(),
        alm_vertices,
        np.ascontiguousarray(edges, dtype=np.int64),
        np.ascontiguousarray(left, dtype=np.int64),
        np.ascontiguousarray(right, dtype=np.int64),
        ones,
        ones,
        out,
    )
    return out


def project_alm(alm, det: DetectorModel) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """(p_hat (A, n_det) = sum_m mu_m p_m (eq. 2), per-label sinograms (M, A, n_det))."""
    edges, left, right = alm.interface_edges()
    per_label = project_label_sinograms(alm.vertices, edges, left, right, alm.num_labels, det)
    return np.tensordot(alm.attenuations, per_label, axes=1), per_label


@numba.njit(cache=True)
def _triangle_matrix_kernel(
    kind, e_u, ray, source, distance, axis_u, u0, du, n_det, vertices, triangles, rows, cols, vals
):  # noqa: ANN001
    """COO entries of the mesh system matrix: each triangle's three edges projected alone."""
    n_ang = e_u.shape[0]
    hand = e_u[0, 0] * ray[0, 1] - e_u[0, 1] * ray[0, 0]
    sgn_frame = -1.0 if hand > 0 else 1.0
    count = 0
    for tri in range(triangles.shape[0]):
        for j in range(3):
            a = triangles[tri, j]
            b = triangles[tri, (j + 1) % 3]
            ax = vertices[a, 0]
            ay = vertices[a, 1]
            ex = vertices[b, 0] - ax
            ey = vertices[b, 1] - ay
            for k in range(n_ang):
                if kind == PARALLEL:
                    sa = ax * e_u[k, 0] + ay * e_u[k, 1] + axis_u
                    sb = vertices[b, 0] * e_u[k, 0] + vertices[b, 1] * e_u[k, 1] + axis_u
                else:
                    wx = ax - source[k, 0]
                    wy = ay - source[k, 1]
                    sa = axis_u + distance * (wx * e_u[k, 0] + wy * e_u[k, 1]) / (
                        wx * ray[k, 0] + wy * ray[k, 1]
                    )
                    wx = vertices[b, 0] - source[k, 0]
                    wy = vertices[b, 1] - source[k, 1]
                    sb = axis_u + distance * (wx * e_u[k, 0] + wy * e_u[k, 1]) / (
                        wx * ray[k, 0] + wy * ray[k, 1]
                    )
                if sa == sb:
                    continue
                sign = sgn_frame if sb > sa else -sgn_frame
                i0 = max(0, int(np.ceil((min(sa, sb) - u0) / du)))
                i1 = min(n_det - 1, int(np.ceil((max(sa, sb) - u0) / du)) - 1)
                for i in range(i0, i1 + 1):
                    ox, oy, rx, ry = _ray(kind, e_u, ray, source, distance, axis_u, k, u0 + i * du)
                    denom = rx * ey - ry * ex
                    if denom == 0.0:
                        continue
                    t = ((ax - ox) * ey - (ay - oy) * ex) / denom
                    if count < rows.shape[0]:
                        rows[count] = k * n_det + i
                        cols[count] = tri
                        vals[count] = sign * t
                    count += 1
    return count


def triangle_system_matrix(
    vertices: np.ndarray, triangles: np.ndarray, det: DetectorModel
) -> sp.csr_matrix:
    """Sparse A (A * n_det, F): column t is triangle t's unit-attenuation sinogram (paper A eq. 8-9)."""
    args = (
        *det.kernel_args(),
        vertices,
        np.ascontiguousarray(triangles, dtype=np.int64),
    )
    empty_i = np.zeros(0, dtype=np.int64)
    count = _triangle_matrix_kernel(*args, empty_i, empty_i, np.zeros(0))
    rows = np.zeros(count, dtype=np.int64)
    cols = np.zeros(count, dtype=np.int64)
    vals = np.zeros(count)
    _triangle_matrix_kernel(*args, rows, cols, vals)
    mat = sp.coo_matrix((vals, (rows, cols)), shape=(det.n_angles * det.n_det, len(triangles)))
    return mat.tocsr()


@numba.njit(cache=True)
def _sample_kernel(s, sino, u0, du, out):  # noqa: ANN001
    n_ang, n_pts = s.shape
    n_det = sino.shape[1]
    for p in range(n_pts):
        acc = 0.0
        for k in range(n_ang):
            x = (s[k, p] - u0) / du
            i = int(np.floor(x))
            w = x - i
            if 0 <= i < n_det:
                acc += (1.0 - w) * sino[k, i]
            if 0 <= i + 1 < n_det:
                acc += w * sino[k, i + 1]
        out[p] = acc


def sample_residual_sum(points: np.ndarray, residual: np.ndarray, det: DetectorModel) -> np.ndarray:
    """sum over angles of the residual linearly interpolated at each point's detector position
    (the sum in paper A eq. 7), shape (P,)."""
    s = det.project_points(points)
    out = np.zeros(len(points))
    _sample_kernel(s, np.ascontiguousarray(residual, dtype=np.float64), det.u0, det.du, out)
    return out
