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
        starts = []
        # foreground above 20 % of the peak, and above 2 %: a body 20x fainter than a small
        # dense insert lies below the first, and every start then put both centres on the insert
        for floor in (0.2, 0.02):
            fg = values[values > floor * hi]
            lo_fg = float(np.percentile(fg, 1)) if len(fg) else 0.5 * hi
            quantiles = (np.arange(clusters - 1) + 0.5) / (clusters - 1)
            starts += [
                np.concatenate([[0.0], np.linspace(lo_fg, hi, clusters - 1)]),
                np.concatenate([[0.0], np.quantile(fg if len(fg) else values, quantiles)]),
            ]
        if hi > 0:  # contrasts spread over decades
            starts.append(np.concatenate([[0.0], np.geomspace(0.01 * hi, hi, clusters - 1)]))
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
    labels = remove_halo_components(labels, nu, centres, *_mesh_neighbourhood(triangles, labels))
    attenuations = centres.copy()
    attenuations[0] = 0.0
    return ALM(vertices, triangles, labels, attenuations, half), nu


def image_tv_alm(
    data: np.ndarray,
    geometry: object,
    shape: tuple[int, int],
    *,
    materials: int,
    edge_length: float = 4.0,
    weight: float = 0.01,
    iterations: int = 100,
    supersample: int = 2,
) -> tuple[ALM, np.ndarray]:
    """``init=tv_image``: the foundation's pixel TV reconstruction (weight ``weight`` * mean|A^T p|,
    ``iterations`` PDHG steps, x >= 0), k-means of the pixel values into ``materials`` (background
    pinned at 0), and the regular l0 mesh labelled by the majority of the pixel labels under each
    triangle (``supersample``^2 point samples per pixel). Returns (ALM, the TV image in the
    data's units per pixel)."""
    import torch

    from algorithms.operators.projector import make_projector
    from algorithms.recon.tv import tv

    op = make_projector(geometry)  # type: ignore[arg-type]
    y = torch.as_tensor(np.asarray(data), dtype=torch.float32)
    lam = weight * float(op.adjoint(y).abs().mean())
    voxel = float(geometry.volume.voxel_size[0])  # type: ignore[attr-defined]
    image = tv(op, y, lam, iterations=iterations).image.numpy().astype(np.float64) * voxel
    pixel_labels, centres = pixel_clusters(image, materials)
    vertices, triangles, half = regular_mesh(shape, edge_length)
    labels = _majority_labels(vertices, triangles, half, pixel_labels, materials, supersample)
    attenuations = centres.copy()
    attenuations[0] = 0.0
    return ALM(vertices, triangles, labels, attenuations, half), image


def _halo_clusters(labels: np.ndarray, clusters: int, radius: int = 2) -> np.ndarray:
    """Mask of the clusters (by increasing centre) that are partial-volume halos: most of their
    pixels lie within ``radius`` px of both a lower and a higher cluster (a blurred edge between
    two materials), which no real region of at least 2 radius + 1 px does."""
    from scipy.ndimage import maximum_filter, minimum_filter

    size = 2 * radius + 1
    low = minimum_filter(labels, size=size, mode="nearest")
    high = maximum_filter(labels, size=size, mode="nearest")
    halo = np.zeros(clusters, dtype=bool)
    for k in range(1, clusters - 1):
        sel = labels == k
        if np.any(sel):
            between = (low[sel] < k) & (high[sel] > k)
            halo[k] = float(between.mean()) > 0.5
    return halo


def pixel_clusters(
    image: np.ndarray, materials: int, extra: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """k-means of an image's pixels into ``materials`` clusters (background pinned at 0), with
    the partial-volume clusters removed.

    For k = materials, materials + 1, ... (up to ``extra`` more) clusters: halo clusters
    (``_halo_clusters``) are dropped, neighbouring centres closer than two pooled standard
    deviations are merged (one material split by noise), and the pixels go to the nearest kept
    centre; the first k that keeps exactly ``materials`` clusters wins. When none does, the k
    that keeps the most (the smallest such k) is used and each missing material gets a centre in
    the middle of the largest gap between the kept ones (no pixel carries it; DALM's label moves
    may start it where the data ask). Returns (labels (image shape), centres increasing)."""
    values = image.ravel().astype(np.float64)
    fallback: np.ndarray | None = None
    for k in range(materials, materials + extra + 1):
        labels, centres = kmeans_1d(values, k, fixed_zero=True)
        keep = ~_halo_clusters(labels.reshape(image.shape), k)
        kept: list[tuple[float, float]] = []  # (centre, sd)
        for c in np.nonzero(keep)[0]:
            sel = labels == c
            sd = float(values[sel].std()) if np.any(sel) else 0.0
            if kept and c > 0 and len(kept) > 1:
                prev, prev_sd = kept[-1]
                if centres[c] - prev < 2.0 * np.sqrt(0.5 * (sd**2 + prev_sd**2)):
                    kept[-1] = (0.5 * (prev + centres[c]), max(prev_sd, sd))
                    continue
            kept.append((float(centres[c]), sd))
        found = np.array([c for c, _sd in kept])
        if len(found) == materials:
            return _nearest(values, found).reshape(image.shape), found
        if len(found) < materials and (fallback is None or len(found) > len(fallback)):
            fallback = found
    if fallback is None:
        labels, centres = kmeans_1d(values, materials, fixed_zero=True)
        return labels.reshape(image.shape), centres
    assigned = _nearest(values, fallback).reshape(image.shape)
    centres = fallback.copy()
    while len(centres) < materials:
        gaps = np.diff(centres)
        g = int(np.argmax(gaps))
        centres = np.insert(centres, g + 1, 0.5 * (centres[g] + centres[g + 1]))
        # labels above the inserted centre shift up by one
        assigned = np.where(assigned > g, assigned + 1, assigned)
    return assigned, centres


def _nearest(values: np.ndarray, centres: np.ndarray) -> np.ndarray:
    return np.argmin(np.abs(values[:, None] - centres[None, :]), axis=1).astype(np.int64)


def _mesh_neighbourhood(
    triangles: np.ndarray, labels: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per triangle: the lowest and highest label among the triangles sharing a vertex with it,
    and its connected component within its label (across shared edges)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_tri = len(triangles)
    n_vert = int(triangles.max()) + 1
    vmin = np.full(n_vert, np.iinfo(np.int64).max)
    vmax = np.full(n_vert, -1)
    for j in range(3):
        np.minimum.at(vmin, triangles[:, j], labels)
        np.maximum.at(vmax, triangles[:, j], labels)
    low = vmin[triangles].min(axis=1)
    high = vmax[triangles].max(axis=1)
    _half, twin = edge_table(triangles)
    own = np.arange(3 * n_tri)
    ta, tb = own % n_tri, np.where(twin >= 0, twin % n_tri, 0)
    keep = (twin >= 0) & (labels[ta] == labels[tb])
    graph = coo_matrix((np.ones(int(keep.sum())), (ta[keep], tb[keep])), shape=(n_tri, n_tri))
    _n, comp = connected_components(graph, directed=False)
    return low, high, comp


def _pixel_neighbourhood(
    labels: np.ndarray, radius: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel: the lowest and highest label within ``radius`` px, and its connected component
    within its label (4-connected), all flattened."""
    from scipy.ndimage import label as components
    from scipy.ndimage import maximum_filter, minimum_filter

    size = 2 * radius + 1
    low = minimum_filter(labels, size=size, mode="nearest")
    high = maximum_filter(labels, size=size, mode="nearest")
    comp = np.zeros(labels.shape, dtype=np.int64)
    offset = 0
    for k in np.unique(labels):
        lab, count = components(labels == k)
        comp[lab > 0] = lab[lab > 0] + offset
        offset += count
    return low.ravel(), high.ravel(), comp.ravel()


def remove_halo_components(
    labels: np.ndarray,
    values: np.ndarray,
    centres: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    comp: np.ndarray,
) -> np.ndarray:
    """Partial-volume halos at the component level: a connected region of an intermediate label
    k most of whose cells touch both a lower and a higher label (a blurred edge between two other
    materials, e.g. a ring of 'mid' around a dense inclusion in a light matrix) goes to the
    nearest other centre, cell by cell. Real regions of k are thicker than the neighbourhood and
    keep their label. All arrays flat, one entry per cell (pixel or triangle)."""
    out = labels.copy()
    between = (low < labels) & (high > labels)
    n_comp = int(comp.max()) + 1
    frac = np.bincount(comp, weights=between, minlength=n_comp) / np.maximum(
        np.bincount(comp, minlength=n_comp), 1
    )
    halo = frac[comp] > 0.5
    if not np.any(halo):
        return out
    dist = np.abs(values[halo, None] - centres[None, :])
    dist[np.arange(int(halo.sum())), labels[halo]] = np.inf
    out[halo] = np.argmin(dist, axis=1)
    return out


def _majority_labels(
    vertices: np.ndarray,
    triangles: np.ndarray,
    half: tuple[float, float],
    pixel_labels: np.ndarray,
    materials: int,
    supersample: int,
) -> np.ndarray:
    """Label of each triangle: the most frequent pixel label among the sample points it holds
    (the label at its centroid when it holds none)."""
    from algorithms.dalm.alm import _rasterize_kernel

    ny, nx = pixel_labels.shape
    s = max(1, int(supersample))
    hx, hy = half
    owner = np.full((ny * s, nx * s), -1, dtype=np.int64)
    n_tri = len(triangles)
    _rasterize_kernel(
        vertices,
        triangles,
        np.arange(n_tri),
        ny * s,
        nx * s,
        2 * hx / (nx * s),
        2 * hy / (ny * s),
        hx,
        hy,
        owner,
    )
    fine = np.repeat(np.repeat(pixel_labels, s, axis=0), s, axis=1)
    hit = owner >= 0
    votes = np.bincount(owner[hit] * materials + fine[hit], minlength=n_tri * materials).reshape(
        n_tri, materials
    )
    centroid = vertices[triangles].mean(axis=1)
    col = np.clip(((centroid[:, 0] + hx) / (2 * hx) * nx).astype(np.int64), 0, nx - 1)
    row = np.clip(((hy - centroid[:, 1]) / (2 * hy) * ny).astype(np.int64), 0, ny - 1)
    labels = np.argmax(votes, axis=1).astype(np.int64)
    empty = votes.sum(axis=1) == 0
    labels[empty] = pixel_labels[row[empty], col[empty]]
    return labels
