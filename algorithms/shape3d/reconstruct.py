"""Shape from projections (paper B §4): deform template surfaces and fit attenuations to the data.

Objective (eq. 12, terms averaged as in the authors' code so that the defaults are size-free):

    E(V, mu) = mean_valid (p(V, mu) - p_hat)^2 + alpha E_lap + beta E_edge + gamma E_flat
               (+ kappa E_nest for nested parts)

with p the mesh projection (``projector.py``), E_lap/E_edge/E_flat of eq. 9-11 (``losses.py``)
and E_nest the one-sided penalty that keeps an inner part inside its outer part. Pixels whose
rays cross the mesh an odd number of times are excluded and counted. Vertices live in the
normalised domain (-1, 1)^3 (half the detector's field of view is 1), so learning rates and
weights do not depend on the units; attenuations are fitted per unit of that domain and converted
back to the geometry's units at the end.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import torch

from algorithms.geometry import Cone3D, Parallel3D
from algorithms.noise_estimate import relative_noise_level
from algorithms.operators.base import resolve_device
from algorithms.progress import Callback, IterationState, notify
from algorithms.shape3d.largesteps import AdamUniform, SmoothingSystem
from algorithms.shape3d.losses import (
    MeshStructure,
    edge_term,
    flatten_term,
    laplacian_term,
    nesting_penalty,
    nesting_violations,
    smoothed_curvature_normal,
)
from algorithms.shape3d.mesh import MeshPart, concat_parts, remesh, split_vertices, template
from algorithms.shape3d.moments import projection_moments, rotation_to
from algorithms.shape3d.projector import MeshProjector, MeshTopology, ProjectionOutput

Template = Literal["sphere", "torus", "nested"]
Optimizer = Literal["adam", "largesteps"]
AttenuationEstimate = Literal["joint", "isotropic"]


@dataclass(frozen=True)
class ShapeOptions:
    """Options of :func:`reconstruct_shape` (defaults: paper B §5.1)."""

    template: Template = "sphere"
    radius: float = 0.4
    # torus template's tube radius as a fraction of ``radius`` (the authors' 0.6): a thin tube
    # grows outward into the ring; a thick one must retract from the ring's hole, and what it
    # leaves there collapses into thin webs (ring_b at 128^2, eta 0.4: 0.6 -> 0.0366, 0.45 ->
    # 0.0309, 0.3 -> 0.0246 residual; ring_a 0.0144 / - / 0.0153)
    torus_tube: float = 0.3
    iterations: int = 500
    learning_rate: float = 0.01
    lr_halve_at: int = 400
    laplacian: float = 10.0  # alpha
    # Noise-aware alpha (not in the paper, which picks its weights per dataset): alpha is scaled
    # by 1 + (eta_hat / laplacian_noise_ref)^2 * laplacian_measurements_ref / M, eta_hat the
    # relative noise level estimated blindly from the data (noise_estimate.py), M the number of
    # measurements; 0 = off. The 1 / M is the MAP weight of a prior against a mean-squared data
    # term (noise variance / M); the reference was tuned at 30 angles, 128^2 (0.1) and lowered to
    # 0.08 with the curvature reference, which removes most of alpha's bias (ring_b at 192^2).
    laplacian_noise_ref: float = 0.08
    laplacian_measurements_ref: int = 30 * 128 * 128
    edge: float = 4.0  # beta, from {1, 2, 4, 8, 16, 32}
    # The edge term's gradient restricted to the surface's tangent planes: it still evens out the
    # edge lengths, but no longer acts as mean-curvature flow, which shrinks thin tubes and
    # fills a ring's hole where the hole is narrower than the tube (ring_b, 192^2, eta 0.4:
    # residual 0.0180 -> 0.0157).
    edge_tangential: bool = True
    # Curvature reference: from ``curvature_reference_from`` on (None = 20 iterations after the
    # last remesh, or 40 % of the iterations without remeshing), the Laplacian penalises each
    # umbrella's departure from the surface's own curvature normal, smoothed over
    # ``curvature_reference_passes`` rings and refreshed every ``curvature_reference_every``
    # iterations: vertex noise is still damped, curved parts are no longer flattened (the
    # uniform Laplacian fills the inner side of tight bends). False = the plain eq. 9.
    curvature_reference: bool = True
    curvature_reference_from: int | None = None
    curvature_reference_every: int = 50
    curvature_reference_passes: int = 16
    # Keep gamma's flattening term once the curvature reference is on (False: drop it then). It
    # penalises every dihedral angle, so it too flattens tight bends.
    flatten_after_reference: bool = False
    flatten: float = 0.01  # gamma
    nesting: float = 1000.0  # kappa, weight of the non-intersection penalty
    nesting_margin_px: float = 1.0
    optimizer: Optimizer = "adam"
    smoothing: float = 20.0  # lambda of M = I + lambda L ("large steps")
    remesh_at: tuple[int, ...] = (60, 120, 180)
    target_faces: int = 20000  # after the first remesh (the paper's final meshes: 18-21k)
    estimate_attenuation: bool = True
    # Re-fit the attenuations by least squares on the current mesh every n iterations until the
    # learning rate is halved (0 = never): Adam's ~lr-sized steps on mu lag far behind the shape.
    attenuation_refit_every: int = 10
    attenuations: tuple[float, ...] | None = None  # initial mu per label >= 1 (geometry units)
    # False: hold ``attenuations`` fixed (known materials) and fit only the surfaces.
    fit_attenuations: bool = True
    # "joint": least squares / Adam with the surfaces. "isotropic" (limited tilt only, see
    # ``_isotropic_rescale``): at each remesh, each surface's extent along the mean beam is set
    # to its in-plane lateral extent and its attenuation jump rescaled to keep the data fit;
    # held fixed after the last remesh.
    attenuation_estimate: AttenuationEstimate = "isotropic"
    isotropic_max_range_deg: float = 90.0  # "isotropic" acts only below this angular range
    # With known attenuations (fit_attenuations=False, parallel beam): the template's radius from
    # the projection mass, sum_pixels p * pixel area = sum_parts jump * volume (see _mass_radius).
    radius_from_mass: bool = True
    # Parallel beam over >= 90°: the template is centred on the object's centroid and a torus's
    # axis turned to the direction of least spread (moments from the projections, moments.py).
    align_template: bool = True
    # Polyak averaging: the result is the mean of the vertex positions and attenuations over the
    # iterations after this one (0 = the last iterate; restarted by a later remesh). Adam's steps never shrink to zero on noisy
    # data, so the last iterate jitters by a fraction of the learning rate around the optimum.
    average_from: int = 400
    # Each detector pixel modelled as the mean of s x s rays over its area (1 = its centre ray):
    # data integrate over the pixel, and a centre-ray model fitted to them is biased at every
    # silhouette (measured: 0.5-1.1 % relative error between centre rays and 3 x 3 rays of the
    # same mesh at 192^2). Costs about s^2 per iteration where it acts.
    detector_supersample: int = 2
    # Iteration after which the s x s model replaces the centre ray (0 = from the start; None =
    # from the learning-rate halving): the centre-ray bias matters once the steps are small and
    # the tail is averaged, so the fine model in the tail alone gets its gain at a fraction of
    # the cost (star, 192^2, eta 0.4: residual 0.0103 centre ray / 0.0099 s = 2 throughout,
    # 230 s / 0.0097 s = 2 in the last 100 iterations, 132 s).
    detector_supersample_from: int | None = None
    # After the fit, one offset d along the vertex normals (within +-offset_refit_px detector
    # pixels) and the attenuations (least squares) re-fitted to the data: the uniform Laplacian
    # shrinks every surface a little (volume -0.5 to -1.4 % at 192^2, eta 0.4) and the attenuation
    # grows to compensate. 0 = off. Not with the limited-tilt "isotropic" rule (its mu is fixed).
    offset_refit_px: float = 0.4
    max_candidates: int = 1_000_000


@dataclass
class ShapeResult:
    """Fitted surfaces (world units) with attenuations per label and the optimisation record."""

    parts: list[MeshPart]
    attenuations: dict[int, float]  # label -> mu (per unit length of the geometry's units)
    convergence: list[dict[str, float]]
    events: list[dict] = field(default_factory=list)  # remeshes and nesting checks
    projections: np.ndarray | None = None
    broken_pixels: int = 0
    seconds: float = 0.0

    def volumes(self) -> dict[int, float]:
        """Volume of the material of each label: its surface's volume minus the parts inside it."""
        vol: dict[int, float] = {}
        for p in self.parts:
            vol[p.inside] = vol.get(p.inside, 0.0) + p.volume
            if p.outside:
                vol[p.outside] = vol.get(p.outside, 0.0) - p.volume
        return vol


def normalisation_scale(geometry: Parallel3D | Cone3D) -> float:
    """World length of 1 normalised unit: half the detector's field of view at the rotation axis."""
    row_sp, col_sp = geometry.det_spacing
    half = 0.5 * min(geometry.det_cols * col_sp, geometry.det_rows * row_sp)
    if isinstance(geometry, Cone3D):
        half /= geometry.magnification
    return float(half)


def _mesh_tensors(parts: list[MeshPart], device: torch.device, dtype: torch.dtype):  # noqa: ANN202
    v, f, labels, vpart = concat_parts(parts)
    faces = torch.as_tensor(f, device=device)
    return (
        torch.as_tensor(v, dtype=dtype, device=device),
        faces,
        torch.as_tensor(labels, device=device),
        vpart,
        MeshTopology.from_faces(faces),
        MeshStructure.build(torch.as_tensor(f), len(v)).to(device, dtype),
    )


def _nested_pairs(parts: list[MeshPart]) -> list[tuple[int, int]]:
    """(inner, outer) part indices: the inner part's outside label is the outer part's inside."""
    return [
        (i, j)
        for i, pi in enumerate(parts)
        for j, pj in enumerate(parts)
        if i != j and pi.outside != 0 and pi.outside == pj.inside
    ]


def reconstruct_shape(
    data: np.ndarray | torch.Tensor,
    geometry: Parallel3D | Cone3D,
    options: ShapeOptions | None = None,
    *,
    initial_parts: list[MeshPart] | None = None,
    device: str = "cpu",
    callback: Callback | None = None,
) -> ShapeResult:
    """Fit closed surfaces and their attenuations to projections ``data`` (angles, rows, cols).

    Update rule: Adam on vertex positions (or on u = (I + lambda L) x with ``optimizer=
    "largesteps"``) and on the attenuations, learning rate halved at ``lr_halve_at``; remeshing
    (ACVD, isotropic) at ``remesh_at``, the first to ``target_faces``, later ones at the current
    resolution (repair; back to ``target_faces`` if the first did not take); the vertex optimiser's state is reset at each remesh (vertices are new),
    the attenuations' state is kept. ``initial_parts`` (normalised coordinates) overrides the
    template. The callback gets ``residual`` (relative data misfit), ``objective``, ``broken``.
    """
    opt = options or ShapeOptions()
    dev = resolve_device(device)
    dtype = torch.float32
    start = time.perf_counter()
    scale = normalisation_scale(geometry)
    y = torch.as_tensor(np.asarray(data, dtype=np.float32), device=dev)
    if tuple(y.shape) != tuple(geometry.data_shape):
        raise ValueError(
            f"data shape {tuple(y.shape)} does not match the geometry {geometry.data_shape}"
        )
    sub = int(opt.detector_supersample)
    if sub < 1:
        raise ValueError(f"detector_supersample must be >= 1, got {sub}")
    fine_from = opt.detector_supersample_from
    if fine_from is None:
        fine_from = max(opt.lr_halve_at, 0)
    elif fine_from < 0:
        raise ValueError(f"detector_supersample_from must be >= 0, got {fine_from}")
    projectors = {
        s: MeshProjector(
            supersampled_detector(geometry, s), device=dev, max_candidates=opt.max_candidates
        )
        for s in {1, sub}
    }
    model = {"sub": sub if fine_from == 0 else 1}  # the detector model in use
    radius = opt.radius
    if initial_parts is None and opt.radius_from_mass and not opt.fit_attenuations:
        radius = _mass_radius(np.asarray(data), geometry, opt, scale) or opt.radius
    parts = (
        initial_parts
        if initial_parts is not None
        else template(opt.template, radius, opt.torus_tube)
    )
    if initial_parts is None and opt.align_template:
        parts = _aligned_template(parts, np.asarray(data), geometry, scale, opt.template)
    n_labels = max(max(p.inside, p.outside) for p in parts) + 1
    noise_level = relative_noise_level(y.cpu().numpy())
    alpha = opt.laplacian
    if opt.laplacian_noise_ref > 0:
        measurements_ratio = opt.laplacian_measurements_ref / y.numel()
        alpha *= 1.0 + (noise_level / opt.laplacian_noise_ref) ** 2 * measurements_ratio
    y_norm = float(torch.linalg.vector_norm(y))

    x, faces, labels, vpart, topo, struct = _mesh_tensors(parts, dev, dtype)

    def project(xn: torch.Tensor, mu_n: torch.Tensor):  # noqa: ANN202
        weights = (mu_n[labels[:, 0]] - mu_n[labels[:, 1]]) / scale
        s = model["sub"]
        return pool_detector(projectors[s](xn * scale, faces, weights, topo), s)

    # Attenuations in normalised units (mu * scale): least squares on the template's projections.
    if not opt.fit_attenuations and opt.attenuations is None:
        raise ValueError("fit_attenuations=False needs the attenuations")
    if opt.attenuations is not None and len(opt.attenuations) != n_labels - 1:
        raise ValueError(f"attenuations: {n_labels - 1} values expected (labels 1..{n_labels - 1})")
    fit_mu = opt.fit_attenuations
    estimate = opt.estimate_attenuation and fit_mu
    if opt.attenuations is not None:
        mu0 = np.concatenate([[0.0], np.asarray(opt.attenuations, dtype=np.float64)]) * scale
    else:
        mu0 = np.concatenate([[0.0], np.ones(n_labels - 1)]) * scale
    if estimate:
        mu0 = _least_squares_attenuations(project, x, y, n_labels, dev, dtype, fallback=mu0)
    mu_free = torch.tensor(mu0[1:], dtype=dtype, device=dev, requires_grad=fit_mu)
    zero = torch.zeros(1, dtype=dtype, device=dev)
    mu_opt = torch.optim.Adam([mu_free], lr=opt.learning_rate)

    margin = opt.nesting_margin_px * min(geometry.det_spacing) / scale
    if isinstance(geometry, Cone3D):
        margin /= geometry.magnification
    pairs = _nested_pairs(parts)
    events: list[dict] = [
        {
            "event": "noise_estimate",
            "iteration": 0,
            "relative_noise": noise_level,
            "measurements": int(y.numel()),
            "laplacian": alpha,
        }
    ]

    def new_vertex_optimiser(x_now: torch.Tensor):  # noqa: ANN202
        if opt.optimizer == "largesteps":
            system = SmoothingSystem(struct.edges.cpu().numpy(), x_now.shape[0], opt.smoothing)
            u = system.to_u(x_now).requires_grad_(True)
            return u, system, AdamUniform([u], lr=current_lr)
        xv = x_now.detach().clone().requires_grad_(True)
        return xv, None, torch.optim.Adam([xv], lr=current_lr)

    def vertices_of(var: torch.Tensor, system: SmoothingSystem | None) -> torch.Tensor:
        return system.solve(var) if system is not None else var

    beam = _limited_tilt_beam(geometry, opt)
    mu_frozen = False
    current_lr = opt.learning_rate
    var, system, v_opt = new_vertex_optimiser(x)
    records: list[dict[str, float]] = []
    broken = 0
    last_proj: torch.Tensor | None = None
    x_sum: torch.Tensor | None = None
    mu_sum = torch.zeros_like(mu_free.detach())
    averaged = 0
    lap_reference: torch.Tensor | None = None
    cref_from = _curvature_reference_start(opt)
    for it in range(1, opt.iterations + 1):
        if sub > 1 and it == fine_from + 1:
            model["sub"] = sub
            events.append({"event": "detector_supersample", "iteration": it - 1, "rays": sub**2})
        if it == opt.lr_halve_at + 1:
            current_lr *= 0.5
            for o in (v_opt, mu_opt):
                for g in o.param_groups:
                    g["lr"] = current_lr
        if it - 1 in opt.remesh_at and it > 1:
            xs = vertices_of(var, system).detach()
            if beam is not None and not mu_frozen:
                xs, mu_new, info = _isotropic_rescale(
                    parts, xs, vpart, torch.cat([zero, mu_free.detach()]), beam, it - 1
                )
                events.append(info)
                with torch.no_grad():
                    mu_free.copy_(mu_new[1:])
                mu_frozen = (it - 1) == max(opt.remesh_at)
            parts, info = _remesh_parts(
                parts, xs.cpu().double().numpy(), it - 1, opt, first=(it - 1) == min(opt.remesh_at)
            )
            events.append(info)
            x, faces, labels, vpart, topo, struct = _mesh_tensors(parts, dev, dtype)
            var, system, v_opt = new_vertex_optimiser(x)
            x_sum, averaged = None, 0  # new vertices: the average restarts
            lap_reference = None
            mu_sum.zero_()
            if pairs:
                events.append(_check_nesting(parts, pairs, it - 1))

        if (
            estimate
            and not mu_frozen
            and opt.attenuation_refit_every
            and it > 1
            and it <= opt.lr_halve_at
            and (it - 1) % opt.attenuation_refit_every == 0
        ):
            x_now = vertices_of(var, system).detach()
            refit = _least_squares_attenuations(
                project, x_now, y, n_labels, dev, dtype, fallback=None
            )
            if refit is not None:
                with torch.no_grad():
                    mu_free.copy_(torch.as_tensor(refit[1:], dtype=dtype, device=dev))

        t0 = time.perf_counter()
        v_opt.zero_grad(set_to_none=True)
        mu_opt.zero_grad(set_to_none=True)
        xv = vertices_of(var, system)
        mu_n = torch.cat([zero, mu_free])
        out = project(xv, mu_n)
        valid = ~out.broken
        resid = (out.projections - y)[valid]
        data_term = resid.square().mean()
        if (
            cref_from is not None
            and it > cref_from
            and (
                lap_reference is None
                or (it - 1 - cref_from) % max(opt.curvature_reference_every, 1) == 0
            )
        ):
            with torch.no_grad():
                xr = xv.detach()
                lap_reference = smoothed_curvature_normal(
                    xr, _vertex_normals(xr, faces), struct, opt.curvature_reference_passes
                )
        lap = laplacian_term(xv, struct, lap_reference) if alpha else zero.sum()
        edg = (
            edge_term(_tangential(xv, faces) if opt.edge_tangential else xv, struct)
            if opt.edge
            else zero.sum()
        )
        flatten_on = opt.flatten and (lap_reference is None or opt.flatten_after_reference)
        flt = flatten_term(xv, struct) if flatten_on else zero.sum()
        nest = zero.sum()
        if pairs and opt.nesting:
            for i, j in pairs:
                vi = torch.as_tensor(np.nonzero(vpart == i)[0], device=dev)
                vj = torch.as_tensor(np.nonzero(vpart == j)[0], device=dev)
                fi = torch.as_tensor(parts[i].faces, device=dev)
                fj = torch.as_tensor(parts[j].faces, device=dev)
                nest = nest + nesting_penalty(xv[vi], xv[vj], fi, fj, margin)
        loss = data_term + alpha * lap + opt.edge * edg + opt.flatten * flt + opt.nesting * nest
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        v_opt.step()
        if fit_mu and not mu_frozen:
            mu_opt.step()
            with torch.no_grad():
                mu_free.clamp_(min=0.0)
        if 0 < opt.average_from < it:
            with torch.no_grad():
                x_now = vertices_of(var, system).detach()
                x_sum = x_now.clone() if x_sum is None else x_sum + x_now
                mu_sum += mu_free.detach()
                averaged += 1
        broken = out.num_broken
        with torch.no_grad():
            residual = float(torch.linalg.vector_norm(out.projections.detach() - y)) / max(
                y_norm, 1e-30
            )
        last_proj = out.projections.detach()
        rec = {
            "iteration": it,
            "residual": residual,
            "objective": float(loss.detach()),
            "data": float(data_term.detach()),
            "laplacian": float(lap.detach()),
            "edge": float(edg.detach()),
            "flatten": float(flt.detach()),
            "nesting": float(nest.detach()),
            "broken": float(broken),
            "faces": float(faces.shape[0]),
            "lr": current_lr,
            "seconds_forward": t1 - t0,
            "seconds_backward": t2 - t1,
            "seconds_iteration": time.perf_counter() - t0,
        }
        for k, m in enumerate(mu_free.detach().cpu().tolist(), start=1):
            rec[f"mu_{k}"] = m / scale
        records.append(rec)
        stop = notify(
            callback,
            IterationState(
                iteration=it,
                iterations=opt.iterations,
                metrics={k: rec[k] for k in ("residual", "objective", "broken", "faces")},
                stage="shape3d",
            ),
        )
        if stop:
            break

    if x_sum is not None and averaged > 0:
        final_vertices = (x_sum / averaged).cpu().double().numpy()
        with torch.no_grad():
            mu_free.copy_(mu_sum / averaged)
    else:
        final_vertices = vertices_of(var, system).detach().cpu().double().numpy()
    if opt.offset_refit_px > 0 and beam is None:
        pixel = min(geometry.det_spacing) / scale
        if isinstance(geometry, Cone3D):
            pixel /= geometry.magnification
        xf, mu_all, info = _refit_normal_offset(
            project,
            torch.as_tensor(final_vertices, dtype=dtype, device=dev),
            faces,
            y,
            torch.cat([zero, mu_free.detach()]),
            fit_mu,
            pixel,
            opt.offset_refit_px,
        )
        info["iteration"] = len(records)
        events.append(info)
        final_vertices = xf.cpu().double().numpy()
        with torch.no_grad():
            mu_free.copy_(mu_all[1:])
    parts = split_vertices(parts, final_vertices)
    if pairs:
        events.append(_check_nesting(parts, pairs, len(records)))
    mu_final = {k: float(m) / scale for k, m in enumerate(mu_free.detach().cpu().tolist(), start=1)}
    world = [p.scaled(scale) for p in parts]
    return ShapeResult(
        parts=world,
        attenuations=mu_final,
        convergence=records,
        events=events,
        projections=None if last_proj is None else last_proj.cpu().numpy(),
        broken_pixels=broken,
        seconds=time.perf_counter() - start,
    )


def supersampled_detector(geometry: Parallel3D | Cone3D, sub: int) -> Parallel3D | Cone3D:
    """The same geometry with each detector pixel split into sub x sub pixels."""
    if sub == 1:
        return geometry
    return replace(
        geometry,
        det_rows=geometry.det_rows * sub,
        det_cols=geometry.det_cols * sub,
        det_spacing=(geometry.det_spacing[0] / sub, geometry.det_spacing[1] / sub),
        center_offset=geometry.center_offset * sub,
    )


def pool_detector(out: ProjectionOutput, sub: int) -> ProjectionOutput:
    """Sub-pixel projections averaged back to detector pixels; a pixel is broken if any part is."""
    if sub == 1:
        return out
    a, r, c = out.projections.shape
    shape = (a, r // sub, sub, c // sub, sub)
    return ProjectionOutput(
        projections=out.projections.reshape(shape).mean(dim=(2, 4)),
        coverage=out.coverage.reshape(shape).sum(dim=(2, 4)),
        broken=out.broken.reshape(shape).any(dim=4).any(dim=2),
    )


def _aligned_template(
    parts: list[MeshPart],
    data: np.ndarray,
    geometry: Parallel3D | Cone3D,
    scale: float,
    name: str,
) -> list[MeshPart]:
    """The template moved to the data's centroid; a torus also turned into the object's plane.

    A torus template in the wrong plane has to swing its tube through empty space, and the
    parts it vacates collapse into double-layered fins that no projection sees (measured on a
    tilted elliptic ring: a quarter of the fitted area, mean surface distance 1.3 px).
    """
    if not isinstance(geometry, Parallel3D):
        return parts
    moments = projection_moments(data, geometry)
    if moments is None:
        return parts
    shift = np.clip(moments.centroid / scale, -0.5, 0.5)
    rot = rotation_to(moments.least_spread_axis()) if name == "torus" else np.eye(3)
    return [replace(p, vertices=p.vertices @ rot.T + shift) for p in parts]


def _mass_radius(
    data: np.ndarray, geometry: Parallel3D | Cone3D, opt: ShapeOptions, scale: float
) -> float | None:
    """Template radius whose parts carry the data's projection mass at the known attenuations.

    For parallel beam every projection integrates to sum_parts (mu_in - mu_out) * volume; the
    templates scale with the radius r, so r^3 = mass / sum_parts jump * volume(r = 1), with the
    mass the median over angles (robust to a truncated view). Clipped to [0.05, 0.9]; None where
    it does not apply (cone beam, no attenuations, no mass).
    """
    if not isinstance(geometry, Parallel3D) or opt.attenuations is None:
        return None
    row_sp, col_sp = geometry.det_spacing
    mass = float(np.median(data.reshape(data.shape[0], -1).sum(axis=1))) * row_sp * col_sp
    mu = np.concatenate([[0.0], np.asarray(opt.attenuations, dtype=np.float64)]) * scale
    unit = sum(
        (mu[p.inside] - mu[p.outside]) * p.volume
        for p in template(opt.template, 1.0, opt.torus_tube)
    )  # normalised units; the world mass is scale^2 times this at r = 1
    if unit <= 0 or mass <= 0:
        return None
    return float(np.clip((mass / scale**2 / unit) ** (1.0 / 3.0), 0.05, 0.9))


def _limited_tilt_beam(
    geometry: Parallel3D | Cone3D, opt: ShapeOptions
) -> tuple[np.ndarray, np.ndarray] | None:
    """(mean beam direction, in-plane lateral direction) where the isotropic estimate applies."""
    if (
        opt.attenuation_estimate != "isotropic"
        or not opt.fit_attenuations
        or not opt.remesh_at
        or not isinstance(geometry, Parallel3D)
    ):
        return None
    ang = np.asarray(geometry.angles, dtype=np.float64)
    if np.degrees(ang.max() - ang.min()) >= opt.isotropic_max_range_deg:
        return None
    mean = float(np.arctan2(np.sin(ang).mean(), np.cos(ang).mean()))
    d = np.array([np.sin(mean), -np.cos(mean), 0.0])  # the rays travel along d (geometry.py)
    lateral = np.array([np.cos(mean), np.sin(mean), 0.0])  # detector columns, in-plane
    return d, lateral


def _second_moments(v: np.ndarray, f: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Volume, centroid and central second-moment matrix of the solid a closed mesh bounds."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0  # tetrahedra with the origin
    s = a + b + c
    total = vol.sum()
    centroid = (vol[:, None] * s).sum(axis=0) / 4.0 / total
    outer = (
        np.einsum("i,ij,ik->jk", vol, a, a)
        + np.einsum("i,ij,ik->jk", vol, b, b)
        + np.einsum("i,ij,ik->jk", vol, c, c)
        + np.einsum("i,ij,ik->jk", vol, s, s)
    ) / 20.0
    return float(total), centroid, outer / total - np.outer(centroid, centroid)


def _isotropic_rescale(parts, x, vpart, mu_n, beam, iteration):  # noqa: ANN001, ANN202
    """Resolve the attenuation-vs-depth ambiguity of limited tilt with an isotropy prior.

    Within a narrow tilt range the projections fix each surface's lateral shape and the products
    (attenuation jump) x (chord length), but hardly its extent along the beam: a surface thinner
    along the beam with a larger jump fits nearly as well, and the shrinking regularisers drive
    the joint fit there. Rule: each surface's second moment along the mean beam direction is set
    to its second moment along the in-plane lateral direction (well determined by the data), by
    scaling its depth coordinates about its centroid by s, and its jump is divided by s, which
    leaves the central projection unchanged (the projection mass, sum of p = sum jump x volume,
    is kept exactly). The attenuations follow from the jumps along the nesting (outer parts
    first).
    """
    d, lateral = beam
    xs = x.detach().cpu().double().numpy().copy()
    mu = mu_n.detach().cpu().double().numpy().copy()
    jumps = {}
    info: dict = {"event": "isotropic_attenuation", "iteration": iteration, "parts": []}
    for i, p in enumerate(parts):
        idx = np.nonzero(vpart == i)[0]
        v = xs[idx]  # a part's vertices are contiguous and its faces index them locally
        vol, c, cov = _second_moments(v, p.faces)
        depth = float(d @ cov @ d)
        side = float(lateral @ cov @ lateral)
        factor = math.sqrt(side / depth) if depth > 0 and side > 0 and vol > 0 else 1.0
        offset = (v - c) @ d
        xs[idx] = v + np.outer((factor - 1.0) * offset, d)
        jumps[i] = (mu[p.inside] - mu[p.outside]) / factor
        info["parts"].append({"label": p.inside, "depth_scale": factor})
    done = {0}
    pending = list(range(len(parts)))
    while pending:
        progressed = False
        for i in list(pending):
            p = parts[i]
            if p.outside in done:
                mu[p.inside] = mu[p.outside] + jumps[i]
                done.add(p.inside)
                pending.remove(i)
                progressed = True
        if not progressed:
            break
    mu = np.clip(mu, 0.0, None)
    info["attenuations_normalised"] = mu[1:].tolist()
    return (
        torch.as_tensor(xs, dtype=x.dtype, device=x.device),
        torch.as_tensor(mu, dtype=mu_n.dtype, device=mu_n.device),
        info,
    )


def _vertex_normals(x: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Unit normals per vertex, the area-weighted mean of its faces' (outward for our meshes)."""
    f = faces.long()
    n = torch.linalg.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]], dim=1)
    acc = torch.zeros_like(x)
    for k in range(3):
        acc.index_add_(0, f[:, k], n)
    return acc / acc.norm(dim=1, keepdim=True).clamp_min(1e-30)


def _curvature_reference_start(opt: ShapeOptions) -> int | None:
    """The iteration after which the Laplacian is centred on the curvature reference (None: off)."""
    if not opt.curvature_reference:
        return None
    if opt.curvature_reference_from is not None:
        return max(int(opt.curvature_reference_from), 0)
    if opt.remesh_at:
        return max(opt.remesh_at) + 20
    return int(round(0.4 * opt.iterations))


def _tangential(x: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``x`` in value; in gradient, only the part in each vertex's tangent plane passes."""
    normals = _vertex_normals(x.detach(), faces)
    dx = x - x.detach()
    return x - (dx * normals).sum(dim=1, keepdim=True) * normals


def _refit_normal_offset(  # noqa: ANN202
    project, x, faces, y, mu_n, fit_mu: bool, pixel: float, max_px: float, steps: int = 4
):  # noqa: ANN001
    """The offset d along the vertex normals (a grid of 2 steps + 1 points over +-max_px pixels,
    then the parabola through the best three) and, with ``fit_mu``, the attenuations by least
    squares, minimising the mean squared misfit to ``y``. Projections are linear in mu, so each d
    costs one projection per label."""
    normals = _vertex_normals(x, faces)
    n_labels = mu_n.numel()

    def evaluate(d: float) -> tuple[float, torch.Tensor]:
        xd = x + d * normals
        with torch.no_grad():
            outs = []
            for m in range(1, n_labels):
                unit = torch.zeros_like(mu_n)
                unit[m] = 1.0
                outs.append(project(xd, unit))
            valid = ~torch.stack([o.broken for o in outs]).any(dim=0)
            a = torch.stack([o.projections[valid].double() for o in outs], dim=1)
            b = y[valid].double()
            mu = mu_n.double().clone()
            if fit_mu and float(a.abs().sum()) > 0:
                sol = torch.linalg.lstsq(a, b[:, None]).solution.squeeze(1).clamp(min=0.0)
                if bool(torch.all(torch.isfinite(sol))):
                    mu[1:] = sol
            misfit = float((a @ mu[1:] - b).square().mean())
        return misfit, mu.to(mu_n.dtype)

    h = max_px * pixel / steps
    grid = [k * h for k in range(-steps, steps + 1)]
    tried = {d: evaluate(d) for d in grid}
    k = min(range(len(grid)), key=lambda i: tried[grid[i]][0])
    if 0 < k < len(grid) - 1:
        f0, f1, f2 = (tried[grid[i]][0] for i in (k - 1, k, k + 1))
        curvature = f0 - 2 * f1 + f2
        if curvature > 0:
            d_star = grid[k] + 0.5 * h * (f0 - f2) / curvature
            tried[d_star] = evaluate(d_star)
    best = min(tried, key=lambda d: tried[d][0])
    info = {
        "event": "offset_refit",
        "offset_px": best / pixel,
        "misfit_before": tried[0.0][0],
        "misfit_after": tried[best][0],
        "attenuations_normalised": tried[best][1][1:].tolist(),
    }
    return x + best * normals, tried[best][1], info


def _least_squares_attenuations(project, x, y, n_labels, dev, dtype, fallback):  # noqa: ANN001, ANN202
    """mu minimising ||sum_m mu_m P_m - y||^2 over the template's per-label projections P_m."""
    with torch.no_grad():
        basis = []
        for m in range(1, n_labels):
            mu = torch.zeros(n_labels, dtype=dtype, device=dev)
            mu[m] = 1.0
            basis.append(project(x, mu).projections.reshape(-1).double())
        a = torch.stack(basis, dim=1)
        if float(a.abs().sum()) == 0.0:
            return fallback
        sol = torch.linalg.lstsq(a, y.reshape(-1, 1).double()).solution.squeeze(1)
        sol = sol.clamp(min=0.0).cpu().numpy()
    if not np.all(np.isfinite(sol)) or sol.sum() == 0:
        return fallback
    return np.concatenate([[0.0], sol])


def _remesh_parts(
    parts: list[MeshPart], vertices: np.ndarray, iteration: int, opt: ShapeOptions, first: bool
) -> tuple[list[MeshPart], dict]:
    current = split_vertices(parts, vertices)
    areas = [_area(p) for p in current]
    total = sum(areas) or 1.0
    out: list[MeshPart] = []
    info: dict = {"event": "remesh", "iteration": iteration, "parts": []}
    for p, area in zip(current, areas, strict=True):
        share = max(320, int(round(opt.target_faces * area / total)))
        # later remeshes keep the resolution (repair), unless the first one did not take
        target = share if first or len(p.faces) < share // 2 else len(p.faces)
        nv, nf, ok = remesh(p.vertices, p.faces, target)
        out.append(replace(p, vertices=nv, faces=nf))
        info["parts"].append({"faces_before": len(p.faces), "faces_after": len(nf), "ok": ok})
    return out, info


def _area(p: MeshPart) -> float:
    tri = p.vertices[p.faces]
    return float(
        0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    )


def _check_nesting(parts: list[MeshPart], pairs: list[tuple[int, int]], iteration: int) -> dict:
    checks = []
    for i, j in pairs:
        v = nesting_violations(
            (parts[i].vertices, parts[i].faces), (parts[j].vertices, parts[j].faces)
        )
        checks.append({"inner": i, "outer": j, **v, "ok": not any(v.values())})
    return {
        "event": "nesting_check",
        "iteration": iteration,
        "pairs": checks,
        "ok": all(c["ok"] for c in checks),
    }


def relative_volume_error(estimate: float, truth: float) -> float:
    return abs(estimate - truth) / truth if truth else math.inf
