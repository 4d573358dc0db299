"""Initial ALM (paper A §IV): attenuation per triangle of a regular mesh, by mesh FBP (eq. 8-10) or
graph total variation (eq. 11-13, Algorithm 2), then k-means into M materials."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from algorithms.dalm.alm import ALM, edge_table, regular_mesh, triangle_areas
from algorithms.dalm.projection import PARALLEL, DetectorModel, triangle_system_matrix
from algorithms.progress import Callback, IterationState, notify


def graph_incidence(triangles: np.ndarray, weight: float) -> sp.csr_matrix:
    """K (eq. 12): one row per pair of adjacent triangles, +weight and -weight in their columns."""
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
    values: np.ndarray,
    clusters: int,
    weights: np.ndarray | None = None,
    iterations: int = 100,
    fixed_zero: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd's k-means on scalars (weighted); returns (label per value ordered by increasing
    centre, centres). Started from quantiles and from an even spread over the value range, the
    run with the smaller weighted inertia wins (quantile starts alone fall into a local optimum
    when the background dominates). ``fixed_zero`` pins the first centre at 0 (known background)
    and spreads the others over the values that are not background."""
    weights = np.ones_like(values) if weights is None else weights
    lo, hi = np.percentile(values, [0.5, 99.5])
    if fixed_zero:
        fg = values[values > 0.2 * hi]
        lo_fg = float(np.percentile(fg, 1)) if len(fg) else 0.5 * hi
        starts = [
            np.concatenate([[0.0], np.linspace(lo_fg, hi, clusters - 1)]),
            np.concatenate(
                [
                    [0.0],
                    np.quantile(
                        fg if len(fg) else values, (np.arange(clusters - 1) + 0.5) / (clusters - 1)
                    ),
                ]
            ),
        ]
    else:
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
            for k in range(1 if fixed_zero else 0, clusters):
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
    areas = np.abs(triangle_areas(vertices, triangles))
    flat = data.ravel().astype(np.float64)
    if method == "tv":
        nu = graph_tv(system, graph_incidence(triangles, alpha), flat, iterations, callback)
    elif method == "fbp":
        nu = mesh_fbp(system, areas, data.astype(np.float64), det)
    else:
        raise ValueError(f"init must be 'tv', 'fbp' or 'circle', got {method!r}")
    # cluster the flat parts only: triangles straddling an edge hold partial-volume values that
    # otherwise form clusters of their own (and merge two real materials into one)
    _half, twin = edge_table(triangles)
    n_tri = len(triangles)
    nbr = np.where(twin >= 0, twin % n_tri, -1).reshape(3, n_tri).T
    variation = np.where(nbr >= 0, np.abs(nu[:, None] - nu[np.maximum(nbr, 0)]), 0.0).max(axis=1)
    flat_part = variation <= 0.15 * max(float(np.percentile(nu, 99)), 1e-12)
    if flat_part.sum() < materials:
        flat_part[:] = True
    _flat_labels, centres = kmeans_1d(
        nu[flat_part], materials, weights=areas[flat_part], fixed_zero=True
    )
    labels = np.argmin(np.abs(nu[:, None] - centres[None, :]), axis=1).astype(np.int64)
    attenuations = centres.copy()
    attenuations[0] = 0.0
    return ALM(vertices, triangles, labels, attenuations, half), nu
