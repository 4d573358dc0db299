"""Initial ALM (paper A §IV): attenuation per triangle of a regular mesh, by mesh FBP (eq. 8-10) or
graph total variation (eq. 11-13, Algorithm 2), then k-means into M materials."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from algorithms.dalm.alm import ALM, regular_mesh
from algorithms.dalm.projection import PARALLEL, DetectorModel, triangle_system_matrix
from algorithms.progress import Callback, IterationState, notify


def graph_incidence(triangles: np.ndarray, weight: float) -> sp.csr_matrix:
    """K (eq. 12): one row per pair of adjacent triangles, +weight and -weight in their columns."""
    from algorithms.dalm.alm import edge_table

    n_tri = len(triangles)
    _half, twin = edge_table(triangles)
    own = np.arange(3 * n_tri)
    pair = (twin >= 0) & (own < twin)
    t1 = own[pair] % n_tri
    t2 = twin[pair] % n_tri
    n_rows = len(t1)
    rows = np.repeat(np.arange(n_rows), 2)
    cols = np.stack([t1, t2], axis=1).ravel()
    vals = np.tile([weight, -weight], n_rows)
    return sp.csr_matrix((vals, (rows, cols)), shape=(n_rows, n_tri))


def _sparse_norm(mat: sp.spmatrix, iterations: int = 30, seed: int = 0) -> float:
    x = np.random.default_rng(seed).standard_normal(mat.shape[1])
    norm = 0.0
    for _ in range(iterations):
        y = mat.T @ (mat @ x)
        norm = float(np.linalg.norm(y))
        if norm == 0.0:
            return 0.0
        x = y / norm
    return float(np.sqrt(norm))


def graph_tv(
    system: sp.csr_matrix,
    incidence: sp.csr_matrix,
    data: np.ndarray,
    iterations: int,
    callback: Callback | None = None,
) -> np.ndarray:
    """min_nu 1/2 ||A nu - p||^2 + ||K nu||_1, nu >= 0 (eq. 13) by the primal-dual updates of
    Algorithm 2 (eq. 15-19), step sizes tau = sigma = 1 / (||A|| + ||K||)."""
    step = 1.0 / (_sparse_norm(system) + _sparse_norm(incidence))
    nu = np.zeros(system.shape[1])
    q1 = np.zeros(system.shape[0])
    q2 = np.zeros(incidence.shape[0])
    at = system.T.tocsr()
    kt = incidence.T.tocsr()
    for it in range(1, iterations + 1):
        nu_new = np.maximum(nu - step * (at @ q1 + kt @ q2), 0.0)  # eq. 15-16
        bar = 2.0 * nu_new - nu  # eq. 17
        nu = nu_new
        q1 = (q1 + step * (system @ bar - data)) / (1.0 + step)  # eq. 18
        q2 = q2 + step * (incidence @ bar)
        q2 /= np.maximum(1.0, np.abs(q2))  # eq. 19
        if notify(callback, IterationState(it, iterations, {}, stage="init")):
            break
    return nu


def mesh_fbp(
    system: sp.csr_matrix, areas: np.ndarray, data: np.ndarray, det: DetectorModel
) -> np.ndarray:
    """Filtered back-projection onto the mesh (eq. 10): Hann-windowed ramp filter on each
    projection, back-projection by A^T, divided by triangle area (parallel-beam scaling; used as
    an approximation in fan beam)."""
    n_ang, n_det = det.shape
    size = int(2 ** np.ceil(np.log2(2 * n_det)))
    freq = np.fft.rfftfreq(size, d=det.du)
    ramp = np.abs(freq) * (0.5 + 0.5 * np.cos(np.pi * freq / max(freq.max(), 1e-12)))
    filtered = np.fft.irfft(np.fft.rfft(data, n=size, axis=1) * ramp, n=size, axis=1)[:, :n_det]
    back = system.T @ filtered.ravel()
    scale = np.pi / n_ang if det.kind == PARALLEL else np.pi / n_ang
    return np.maximum(scale * back * det.du / np.maximum(areas, 1e-12), 0.0)


def kmeans_1d(
    values: np.ndarray, clusters: int, weights: np.ndarray | None = None, iterations: int = 100
) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd's k-means on scalars (area-weighted); returns (label per value ordered by increasing
    centre, centres). Started from quantiles and from an even spread over the value range, the
    run with the smaller weighted inertia wins (quantile starts alone fall into a local optimum
    when the background dominates)."""
    weights = np.ones_like(values) if weights is None else weights
    lo, hi = np.percentile(values, [0.5, 99.5])
    starts = [
        np.quantile(values, (np.arange(clusters) + 0.5) / clusters),
        np.linspace(lo, hi, clusters),
    ]
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for centres in starts:
        labels = np.zeros(len(values), dtype=np.int64)
        for _ in range(iterations):
            labels = np.argmin(np.abs(values[:, None] - centres[None, :]), axis=1)
            new = centres.copy()
            for k in range(clusters):
                sel = labels == k
                if np.any(sel):
                    new[k] = np.average(values[sel], weights=weights[sel])
            if np.allclose(new, centres):
                break
            centres = new
        inertia = float(np.sum(weights * (values - centres[labels]) ** 2))
        if best is None or inertia < best[0]:
            best = (inertia, labels, centres)
    assert best is not None
    _inertia, labels, centres = best
    order = np.argsort(centres)
    rank = np.empty(clusters, dtype=np.int64)
    rank[order] = np.arange(clusters)
    return rank[labels], centres[order]


def initial_alm(
    data: np.ndarray,
    det: DetectorModel,
    shape: tuple[int, int],
    *,
    materials: int,
    method: str = "tv",
    edge_length: float = 4.0,
    alpha: float = 8.0,
    iterations: int = 200,
    callback: Callback | None = None,
) -> tuple[ALM, np.ndarray]:
    """Regular mesh with edge length l0, nu per triangle by ``method`` ('tv' or 'fbp'), k-means
    into ``materials`` labels (lowest cluster = background, label 0). Returns (ALM, nu)."""
    vertices, triangles, half = regular_mesh(shape, edge_length)
    system = triangle_system_matrix(vertices, triangles, det)
    areas = np.abs(
        0.5
        * np.cross(
            vertices[triangles[:, 1]] - vertices[triangles[:, 0]],
            vertices[triangles[:, 2]] - vertices[triangles[:, 0]],
        )
    )
    flat = data.ravel().astype(np.float64)
    if method == "tv":
        nu = graph_tv(system, graph_incidence(triangles, alpha), flat, iterations, callback)
    elif method == "fbp":
        nu = mesh_fbp(system, areas, data.astype(np.float64), det)
    else:
        raise ValueError(f"init must be 'tv', 'fbp' or 'circle', got {method!r}")
    labels, centres = kmeans_1d(nu, materials, weights=areas)
    attenuations = centres.copy()
    attenuations[0] = 0.0
    return ALM(vertices, triangles, labels, attenuations, half), nu
