"""DALM (paper A Algorithm 3): project the ALM, estimate attenuations (eq. 6), move interfaces (eq. 7)
with DSC, until the mean displacement falls under a threshold or the iteration budget is spent."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from algorithms.dalm import dsc
from algorithms.dalm.alm import ALM, circle_alm, edge_table
from algorithms.dalm.init import image_tv_alm, initial_alm
from algorithms.dalm.projection import (
    DetectorModel,
    project_label_sinograms,
    sample_residual_sum,
    triangle_system_matrix,
)
from algorithms.geometry import Fan2D, Parallel2D
from algorithms.progress import Callback, IterationState, notify


@dataclass(frozen=True)
class DALMParams:
    """Defaults from paper A §VI-B (l0 = 4 px, alpha = 8, 200 PDHG iterations, l1 = 4 px,
    lambda = 0.01, tau = 0.2, at most 500 iterations); lengths in pixels of the volume grid."""

    materials: int = 2
    init: str = "auto"  # tv_image (pixel TV + k-means) at any angular coverage, see docs
    l0: float = 4.0
    alpha: float = 8.0
    pdhg_iterations: int = 200
    l1: float = 4.0
    lam: float = 0.3  # curve-length weight against the normalised data term (see docs/dalm.md)
    tau: float = 0.2
    max_iterations: int = 500
    tol: float = 0.005
    patience: int = 5  # consecutive iterations under tol before stopping
    circle_radius: float = 0.5
    relabel_every: int = 10
    # largest angle gap g over 30 deg: lambda * (g / 30)^2, tol / (g / 30)^2, iterations * g / 30
    wedge_lambda: bool = True
    background_fixed: bool = True
    max_step: float = 1.0  # in units of l1: no vertex is sent further than this per iteration
    # init=tv_image/auto: one start per TV weight (x mean|A^T p|), the lowest final energy wins
    tv_weights: tuple[float, ...] = (0.01, 0.003, 0.001)
    # residual in eq. 7: "edge" integrates it along the interface edges against each vertex's hat
    # function (Gauss points per edge; the exact first variation of eq. 3's data term), "vertex"
    # samples it at each interface vertex (the paper's form; noisier: see docs/dalm.md)
    sampling: str = "edge"
    edge_points: int = 4


@dataclass
class DALMResult:
    alm: ALM
    convergence: list[dict] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    initial_nu: np.ndarray | None = None
    # one entry per start (tv_weight, final energy, iterations, chosen)
    starts: list[dict] = field(default_factory=list)


AUTO_GAP = np.deg2rad(30.0)  # a largest gap between views above this is a limited-angle scan
WEDGE_REFERENCE_PX = 256  # grid size at which the (g/30 deg)^2 boost was tuned


def wedge_boost(wedge: float, shape: tuple[int, ...]) -> float:
    """Factor on the curve-length weight for a missing wedge ``wedge`` = g / 30 deg (>= 1).

    (g/30)^2 on a 256 px grid, shrinking as (N/256)^2 on smaller ones, never below 1: the
    curvature of a feature is larger in pixel units on a coarser grid, and the full boost wiped
    out the small materials there (three_materials +-45 deg: 128 px min Dice 0 with it, 0.944 at
    this rule; 96 px 0 / 0.91; +-60 deg at 64 px 0 / 0.93; docs/dalm.md). Above 256 px the
    measured boost is kept.
    """
    relative = min(1.0, max(shape) / WEDGE_REFERENCE_PX)
    return max(1.0, wedge**2 * relative**2)


def largest_angle_gap(geometry: Parallel2D | Fan2D) -> float:
    """Largest gap (radians) between the view directions modulo pi, wrap-around included: 180/n
    for n angles over a half turn, the missing wedge for a limited-angle scan."""
    theta = np.sort(np.mod(np.asarray(geometry.angles_array(), dtype=np.float64), np.pi))
    if len(theta) < 2:
        return float(np.pi)
    gaps = np.diff(np.concatenate([theta, [theta[0] + np.pi]]))
    return float(gaps.max())


def estimate_attenuations(
    per_label: np.ndarray, data: np.ndarray, current: np.ndarray, fixed: np.ndarray
) -> np.ndarray:
    """Normal equations of paper A eq. 5-6 for the free labels (fixed ones, e.g. the background at
    0, move to the right-hand side); labels absent from the mesh keep their value."""
    n_labels = per_label.shape[0]
    flat = per_label.reshape(n_labels, -1)
    present = np.abs(flat).sum(axis=1) > 0
    free = present & ~fixed
    out = current.copy()
    if not np.any(free):
        return out
    known = ~free
    rhs_data = data.ravel() - current[known] @ flat[known]
    gram = flat[free] @ flat[free].T
    rhs = flat[free] @ rhs_data
    try:
        solution = np.linalg.solve(gram, rhs)
    except np.linalg.LinAlgError:
        solution = np.linalg.lstsq(gram, rhs, rcond=None)[0]
    if np.any(solution < 0):
        # attenuations are non-negative: the same quadratic under mu >= 0 (NNLS on its factor)
        from scipy.optimize import nnls

        eigval, eigvec = np.linalg.eigh(gram)
        root = eigvec * np.sqrt(np.maximum(eigval, 0.0))
        target = (eigvec / np.where(eigval > 1e-12 * eigval.max(), np.sqrt(eigval), np.inf)).T @ rhs
        solution = nnls(root.T, target)[0]
    out[free] = solution
    return out


def edge_residual_sums(
    vertices: np.ndarray, edges: np.ndarray, residual: np.ndarray, det: DetectorModel, points: int
) -> np.ndarray:
    """Residual summed over angles, averaged along each edge a -> b against the hat functions of
    its two ends (Gauss-Legendre, ``points`` per edge), shape (E, 2): the Galerkin form of the
    shape gradient, which sees every detector bin an edge projects onto (a point sample sees
    two), so bin noise averages out along the interface. A constant residual R gives (R, R)."""
    nodes, weights = np.polynomial.legendre.leggauss(points)
    t = 0.5 * (nodes + 1.0)
    w = 0.5 * weights
    a, b = vertices[edges[:, 0]], vertices[edges[:, 1]]
    pts = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
    r = sample_residual_sum(pts.reshape(-1, 2), residual, det).reshape(len(edges), points)
    return np.stack([2.0 * r @ (w * (1.0 - t)), 2.0 * r @ (w * t)], axis=1)


def interface_forces(
    alm: ALM,
    residual_sum_at: np.ndarray,
    tau: float,
    lam: float,
    scale: float,
    interface: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    edge_residual: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Displacements of interface vertices by paper A eq. 7.

    Every interface edge a -> b (label l on its left, k on its right) pushes its two ends along its
    unit normal out of l by (mu_l - mu_k) * R_v, R_v the residual summed over angles at the end's
    detector positions; a vertex takes the length-weighted mean over its interface edges, so
    junctions (three or more labels) get the resultant of their edges' normals. lambda * kappa N
    is the discrete length gradient: the sum over interface edges of the unit vectors leaving the
    vertex over half their summed length (Frenet curvature for two edges, Young's balance at
    junctions). Each edge's push is (mu_l - mu_k) R_v / (|mu_l - mu_k| mu_max) (a diagonal
    preconditioner: the residual becomes a chord-length error in units of the largest
    attenuation) and ``scale`` = 1 / angles averages over angles, so tau and lambda are unit-free.
    ``edge_residual`` (E, 2) per interface edge end (of ``edge_residual_sums``) replaces the vertex
    samples ``residual_sum_at``.
    Returns (vertex indices, displacements (K, 2), mean |displacement| before tau)."""
    edges, left, right = interface if interface is not None else alm.interface_edges()
    inner = right >= 0
    edges, left, right = edges[inner], left[inner], right[inner]
    if edge_residual is not None:
        edge_residual = edge_residual[inner]
    n_vert = len(alm.vertices)
    if len(edges) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2)), 0.0
    a, b = edges[:, 0], edges[:, 1]
    vec = alm.vertices[b] - alm.vertices[a]
    length = np.linalg.norm(vec, axis=1)
    unit = vec / np.maximum(length, 1e-12)[:, None]
    normal = np.stack([unit[:, 1], -unit[:, 0]], axis=1)  # right of a -> b: out of the left label
    jump = alm.attenuations[left] - alm.attenuations[right]
    # per-interface preconditioning: jump * R / (|jump| mu_max) keeps the push's sign and makes a
    # low-contrast interface move as fast as it may (a full jump^2 scaling was unstable on foams:
    # rays through many small holes add up their errors)
    mu_max = max(float(np.max(np.abs(alm.attenuations))), 1e-12)
    gain = np.sign(jump) / mu_max
    weighted = (gain * length)[:, None] * normal
    push = np.zeros((n_vert, 2))
    weight = np.zeros(n_vert)
    tangent = np.zeros((n_vert, 2))
    for column, (end, sign) in enumerate(((a, 1.0), (b, -1.0))):
        if edge_residual is None:
            np.add.at(push, end, weighted)
        else:
            np.add.at(push, end, weighted * edge_residual[:, column, None])
        np.add.at(weight, end, length)
        np.add.at(tangent, end, sign * unit)
    verts = np.nonzero(weight > 0)[0]
    data_term = push[verts] / weight[verts, None]
    if edge_residual is None:
        data_term = data_term * residual_sum_at[verts, None]
    curvature = tangent[verts] / (0.5 * weight[verts, None])
    force = data_term * scale + lam * curvature
    magnitude = float(np.linalg.norm(force, axis=1).mean())
    return verts, tau * force, magnitude


def _neighbour_labels(alm: ALM) -> np.ndarray:
    """Label across each edge j of every triangle, -1 on the domain boundary, shape (F, 3)."""
    n_tri = len(alm.triangles)
    _half, twin = edge_table(alm.triangles)
    nbr = np.where(twin >= 0, twin % n_tri, -1).reshape(3, n_tri).T
    return np.where(nbr >= 0, alm.labels[np.maximum(nbr, 0)], -1)


def relabel_triangles(
    alm: ALM,
    residual: np.ndarray,
    det: DetectorModel,
    lam: float,
    scale: float = 1.0,
    max_fraction: float = 0.02,
) -> int:
    """Label moves: give a triangle another label where that lowers the energy (3).

    DSC alone cannot open a hole inside a region, start a material no front reaches (the paper's
    circle-initialisation limit, §IV), or finish off a one-triangle-wide filament whose residual
    has gone flat. With A_t the triangle's sinogram and d = mu_new - mu_old, the energy changes by
    exactly -d <r, A_t> + d^2/2 ||A_t||^2 + lambda * (change of interface length); triangles are
    screened with a centroid back-projection, scored exactly, and changed in order of the largest
    decrease, no two sharing a vertex (so the scores stay exact)."""
    if alm.num_labels < 2:
        return 0
    n_tri = len(alm.triangles)
    nbr_lab = _neighbour_labels(alm)
    corners = alm.vertices[alm.triangles]
    lengths = np.linalg.norm(corners[:, [1, 2, 0]] - corners, axis=2)
    inside = nbr_lab >= 0
    old_iface = ((nbr_lab != alm.labels[:, None]) & inside) * lengths
    # change of interface length for every (triangle, new label)
    labels_all = np.arange(alm.num_labels)
    new_iface = ((nbr_lab[:, :, None] != labels_all[None, None, :]) & inside[:, :, None]) * lengths[
        :, :, None
    ]
    d_len = new_iface.sum(axis=1) - old_iface.sum(axis=1)[:, None]
    areas = alm.areas()
    approx = sample_residual_sum(corners.mean(axis=1), residual, det) * areas / det.du
    deltas = alm.attenuations[None, :] - alm.attenuations[alm.labels][:, None]
    gain = scale * deltas * approx[:, None] - lam * d_len
    gain[np.arange(n_tri), alm.labels] = -np.inf
    best = np.argmax(gain, axis=1)
    score = gain[np.arange(n_tri), best]
    n_keep = max(1, int(max_fraction * n_tri))
    order = np.argsort(-score)[:n_keep]
    order = order[score[order] > 0]
    if len(order) == 0:
        return 0
    system = triangle_system_matrix(alm.vertices, alm.triangles[order], det).tocsc()
    inner = system.T @ residual.ravel()
    sq = np.asarray(system.multiply(system).sum(axis=0)).ravel()
    d = deltas[order, best[order]]
    change = scale * (-d * inner + 0.5 * d * d * sq) + lam * d_len[order, best[order]]
    used = np.zeros(len(alm.vertices), dtype=bool)
    done = 0
    for q in np.argsort(change):
        if change[q] >= 0:
            break
        tri = alm.triangles[order[q]]
        if used[tri].any():
            continue
        used[tri] = True
        alm.labels[order[q]] = int(best[order[q]])
        done += 1
    return done


def _energy(
    alm: ALM, data: np.ndarray, det: DetectorModel, lam: float, mu_ref: float | None = None
) -> tuple[float, float]:
    """Energy (3) of an ALM in the solver's normalised units after re-estimating its attenuations
    (which it updates): 1/2 ||p - p_hat||^2 / (angles mu_ref^2) + lambda * interface length, with
    mu_ref the largest attenuation unless given (the loop's scaling; starts are compared with one
    common mu_ref). Returns (energy, its largest attenuation)."""
    edges, left, right = alm.interface_edges()
    per_label = project_label_sinograms(alm.vertices, edges, left, right, alm.num_labels, det)
    alm.attenuations = estimate_attenuations(per_label, data, alm.attenuations, alm.fixed)
    residual = data - np.tensordot(alm.attenuations, per_label, axes=1)
    mu_max = max(float(np.max(np.abs(alm.attenuations))), 1e-12)
    ref = mu_max if mu_ref is None else mu_ref
    inner = right >= 0
    length = float(
        np.linalg.norm(alm.vertices[edges[inner, 1]] - alm.vertices[edges[inner, 0]], axis=1).sum()
    )
    data_term = 0.5 * float(np.sum(residual**2)) / (det.n_angles * ref**2)
    return float(data_term + lam * length), mu_max


def _deform(
    alm: ALM,
    data: np.ndarray,
    det: DetectorModel,
    params: DALMParams,
    lam: float,
    tol: float,
    max_iterations: int,
    mu_scale: float,
    timings: dict[str, float],
    callback: Callback | None,
    truth_attenuations: np.ndarray | None,
    start: int,
    starts: int,
) -> tuple[list[dict], bool]:
    """Algorithm 3's loop on ``alm`` (in place): project, estimate attenuations, displace, label
    moves, DSC. Returns (the per-iteration records, whether the callback asked to stop)."""
    dsc_params = dsc.DSCParams(edge_length=params.l1)
    records: list[dict] = []
    n_angles = det.n_angles
    calm = 0
    # adaptive step: tau is the largest step; halved whenever the energy went up (the data term's
    # curvature grows with the object's complexity: crosstalk along rays), regrown by 10% a step
    step = 1.0
    previous_energy = np.inf
    for it in range(1, max_iterations + 1):
        t1 = time.perf_counter()
        topo = dsc.build_topology(alm)
        edges, left, right = alm.interface_edges(topo.neighbours)
        per_label = project_label_sinograms(alm.vertices, edges, left, right, alm.num_labels, det)
        alm.attenuations = estimate_attenuations(per_label, data, alm.attenuations, alm.fixed)
        estimate = np.tensordot(alm.attenuations, per_label, axes=1)
        residual = data - estimate
        r_sum = np.zeros(len(alm.vertices))
        edge_r = None
        if params.sampling == "edge":
            edge_r = edge_residual_sums(alm.vertices, edges, residual, det, params.edge_points)
        else:
            movable = np.nonzero(topo.interface & ~topo.boundary)[0]
            r_sum[movable] = sample_residual_sum(alm.vertices[movable], residual, det)
        mu_max = max(float(np.max(np.abs(alm.attenuations))), 1e-12)
        scale = 1.0 / (n_angles * mu_max**2)
        inner = right >= 0
        length = float(
            np.linalg.norm(
                alm.vertices[edges[inner, 1]] - alm.vertices[edges[inner, 0]], axis=1
            ).sum()
        )
        energy = 0.5 * float(np.sum(residual**2)) * scale + lam * length
        rose = energy > previous_energy * (1.0 + 1e-4)
        step = max(step * 0.5, 1.0 / 16) if rose else min(1.0, step * 1.1)
        previous_energy = energy
        verts, disp, magnitude = interface_forces(
            alm, r_sum, params.tau * step, lam, 1.0 / n_angles, (edges, left, right), edge_r
        )
        keep = ~topo.boundary[verts]
        verts, disp = verts[keep], disp[keep]
        cap = params.max_step * params.l1
        norms = np.linalg.norm(disp, axis=1)
        disp *= np.minimum(1.0, cap / np.maximum(norms, 1e-12))[:, None]
        timings["projection_and_estimates"] += time.perf_counter() - t1
        record = {
            "iteration": it,
            "residual": float(np.mean(residual**2)) * mu_scale**2,
            "attenuations": (alm.attenuations * mu_scale).tolist(),
            "mean_displacement": float(np.linalg.norm(disp, axis=1).mean()) if len(disp) else 0.0,
            "force": magnitude,
            "energy": energy,
            "objective": energy,  # the contract's name for what is minimised
            "step": params.tau * step,
            "vertices": len(alm.vertices),
            "triangles": len(alm.triangles),
            "interface_vertices": int(topo.interface.sum()),
        }
        if truth_attenuations is not None:
            record["attenuation_error"] = float(
                np.mean(np.abs(alm.attenuations * mu_scale - np.asarray(truth_attenuations)))
            )
        t2 = time.perf_counter()
        relabelled = 0
        if params.relabel_every and it % params.relabel_every == 0:
            relabelled = relabel_triangles(alm, residual, det, lam, scale)
        record["relabelled"] = relabelled
        dsc.deform(alm, verts, disp, dsc_params, resize_mesh=it % dsc_params.resize_every == 0)
        timings["deformation"] += time.perf_counter() - t2
        records.append(record)
        stop = notify(
            callback,
            IterationState(
                start * max_iterations + it,
                starts * max_iterations,
                {
                    "residual": record["residual"],
                    "mean_displacement": record["mean_displacement"],
                    "start": start + 1,
                },
                estimate=alm.copy,
                stage="deform",
            ),
        )
        if stop:
            return records, True
        # the proposed (not the step-damped) displacement decides convergence
        calm = calm + 1 if params.tau * magnitude < tol and relabelled == 0 else 0
        if calm >= params.patience:
            break
    return records, False


def dalm(
    data: np.ndarray,
    geometry: Parallel2D | Fan2D,
    params: DALMParams | None = None,
    *,
    callback: Callback | None = None,
    truth_attenuations: np.ndarray | None = None,
) -> DALMResult:
    """Segment a 2D sinogram (angles, detector) into ``params.materials`` labels (background
    included) by deforming an attenuation-labelled mesh (paper A Algorithm 3).

    With ``init=tv_image`` (and ``auto``) the loop runs once from each TV weight in
    ``params.tv_weights`` and keeps the result of lowest energy (3): which TV smoothing gives the
    best starting topology depends on the object (fine pores want little, many close materials
    want more), and the energy the method minimises tells them apart without the truth.

    Works in pixel units of ``geometry.volume``; the returned ALM's vertices are in pixels (x right,
    y up, origin at the grid centre) and its attenuations per pixel: divide by the voxel size for
    per-unit-length values. ``truth_attenuations`` (per pixel) adds the paper's Fig. 9b error to
    the convergence record."""
    params = params or DALMParams()
    if params.materials < 2:
        raise ValueError(
            f"materials counts the background too and must be >= 2, got {params.materials}"
        )
    if params.sampling not in ("vertex", "edge") or params.edge_points < 1:
        raise ValueError(
            f"sampling must be 'vertex' or 'edge' with edge_points >= 1, got {params.sampling!r}"
            f" and {params.edge_points}"
        )
    if not params.tv_weights or any(not (w > 0.0) for w in params.tv_weights):
        raise ValueError(
            f"tv_weights must be one or more positive numbers, got {params.tv_weights}"
        )
    det = DetectorModel.from_geometry(geometry)
    data = np.asarray(data, dtype=np.float64)
    # work in the paper's units (attenuations of order one per pixel) so alpha, lambda and tau
    # mean the same whatever the data's units: the scale is the attenuation a chord as long as
    # the detector would need to reach the largest measured value
    mu_scale = max(float(np.max(np.abs(data))), 1e-30) / (det.n_det * det.du)
    data = data / mu_scale
    if data.shape != det.shape:
        raise ValueError(f"sinogram shape {data.shape} does not match the geometry {det.shape}")
    shape = (int(geometry.volume.shape[0]), int(geometry.volume.shape[1]))
    timings = {"initialisation": 0.0, "projection_and_estimates": 0.0, "deformation": 0.0}
    t0 = time.perf_counter()
    gap = largest_angle_gap(geometry)
    init = params.init
    if init == "auto":
        # re-measured with the limited-angle budget below: the pixel TV init is as good as the
        # graph TV at +-45 and +-60 deg on two and three materials and far better on six at
        # +-60 deg (docs/dalm.md), so auto no longer switches to the graph TV there
        init = "tv_image"
    # a missing wedge wider than AUTO_GAP: the length prior has to fill in the interfaces no ray
    # grazes, so its weight grows with the wedge (less on coarse grids, see wedge_boost); the
    # interfaces the data do not fix settle slowly, so the stopping tolerance shrinks with the
    # square of the wedge and the iteration budget grows with it
    wedge = max(gap, AUTO_GAP) / AUTO_GAP if params.wedge_lambda else 1.0
    lam = params.lam * wedge_boost(wedge, shape)
    tol = params.tol / wedge**2
    max_iterations = int(round(params.max_iterations * wedge))
    weights: tuple[float | None, ...] = tuple(params.tv_weights) if init == "tv_image" else (None,)
    runs: list[tuple[ALM, list[dict], np.ndarray | None]] = []
    starts: list[dict] = []
    for index, weight in enumerate(weights):
        t_init = time.perf_counter()
        alm, nu = _initial(data, geometry, det, shape, params, init, weight)
        alm.fixed = np.zeros(alm.num_labels, dtype=bool)
        alm.fixed[0] = params.background_fixed
        if params.l0 != params.l1:
            dsc.resize(alm, dsc.DSCParams(edge_length=params.l1))
        timings["initialisation"] += time.perf_counter() - t_init
        records, stopped = _deform(
            alm,
            data,
            det,
            params,
            lam,
            tol,
            max_iterations,
            mu_scale,
            timings,
            callback,
            truth_attenuations,
            index,
            len(weights),
        )
        runs.append((alm, records, nu))
        starts.append({"tv_weight": weight, "iterations": len(records), "chosen": False})
        if stopped:
            break
    # the final attenuations for every final mesh, then one data scaling for all starts
    mu_ref = max(_energy(run[0], data, det, lam)[1] for run in runs)
    energies = [_energy(run[0], data, det, lam, mu_ref)[0] for run in runs]
    chosen = int(np.argmin(energies))
    for entry, energy in zip(starts, energies, strict=True):
        entry["energy"] = float(energy)
    starts[chosen]["chosen"] = True
    alm, records, nu = runs[chosen]
    alm.attenuations = alm.attenuations * mu_scale
    timings["total"] = time.perf_counter() - t0
    return DALMResult(alm, records, timings, nu, starts)


def _initial(
    data: np.ndarray,
    geometry: Parallel2D | Fan2D,
    det: DetectorModel,
    shape: tuple[int, int],
    params: DALMParams,
    init: str,
    tv_weight: float | None,
) -> tuple[ALM, np.ndarray | None]:
    """The initial ALM of paper A §IV (``tv``, ``fbp``), of the pixel TV image (``tv_image``, with
    TV weight ``tv_weight``) or one disk (``circle``); returns (ALM, the initial image if any)."""
    if init == "circle":
        alm = circle_alm(shape, params.l0, params.circle_radius)
        if params.materials > 2:
            alm.attenuations = np.linspace(0.0, 1.0, params.materials)
        return alm, None
    if init == "tv_image":
        assert tv_weight is not None
        return image_tv_alm(
            data,
            geometry,
            shape,
            materials=params.materials,
            edge_length=params.l0,
            weight=tv_weight,
        )
    return initial_alm(
        data,
        det,
        shape,
        materials=params.materials,
        method=init,
        edge_length=params.l0,
        alpha=params.alpha,
        iterations=params.pdhg_iterations,
    )
