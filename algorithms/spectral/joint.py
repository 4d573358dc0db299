"""Joint multi-bin reconstruction (paper D eq. 5, Algorithm 1): min_{u>=0} lam/2 ||Au - p||^2 + R(Du).

R is L-inf VTV (eq. 4, the default), TNV (eq. 3) or channel-wise TV (eq. 2), solved with PDHG;
``"sirt"`` reconstructs each bin on its own for reference. The projector A (any image projector
of the foundation, applied per bin through its leading batch axis) and the gradient D act on
u of shape (bins, ny, nx); sinograms p are (bins, angles, detector).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from algorithms.operators._sparse import SparseProjector
from algorithms.operators.base import LinearOperator, power_norm, resolve_device
from algorithms.operators.gradient import Gradient2D
from algorithms.operators.projector import make_projector
from algorithms.progress import Callback, IterationState, notify
from algorithms.recon.functions import (
    BlockFunction,
    ConvexFunction,
    L2Data,
    NonNegative,
    ZeroFunction,
)
from algorithms.recon.pdhg import BlockOperator, pdhg
from algorithms.recon.result import ReconResult

# re-exported: the table lives in a torch-free module, so the service can read it
from algorithms.spectral.iterations import METHODS as METHODS
from algorithms.spectral.iterations import PAPER_ITERATIONS as PAPER_ITERATIONS
from algorithms.spectral.iterations import default_iterations as default_iterations
from algorithms.spectral.regularizers import REGULARIZERS

# ||D|| <= sqrt(8) for 2D forward differences (tight as the grid grows): an exact bound is as
# good as the power method for the step sizes and costs nothing.
GRADIENT_2D_NORM = math.sqrt(8.0)
_NORMS: dict[Any, float] = {}


def make_spectral_operators(
    geometry: Any, device: str = "cpu"
) -> tuple[LinearOperator, LinearOperator]:
    """The foundation's image projector of ``geometry`` and the 2D gradient on its grid."""
    projector = make_projector(geometry, device=device)
    key = (geometry, str(projector.device))
    if key in _NORMS:
        projector._norm_cache = _NORMS[key]
    projector._norm_key = key  # type: ignore[attr-defined]  # projector_norm() computes ||A|| lazily and keeps it per geometry
    if len(projector.domain_shape) != 2:
        raise ValueError(
            f"spectral reconstruction is 2D (one slice); the volume has shape {projector.domain_shape}"
        )
    return projector, Gradient2D(tuple(projector.domain_shape), device=device)


def projector_norm(projector: LinearOperator, iterations: int = 20) -> float:
    """||A|| by 20 power iterations with a 1 % margin, kept on the operator (``_norm_cache``).

    20 iterations agree with 50 to ~0.1 % on tomographic projectors; the margin keeps PDHG's
    step condition safe. ``make_spectral_operators`` also keeps it per geometry, so a screening
    line scanning bag after bag with one geometry pays for it once.
    """
    if projector._norm_cache is None:
        projector._norm_cache = 1.01 * power_norm(projector, iterations=iterations)
        key = getattr(projector, "_norm_key", None)
        if key is not None:
            if len(_NORMS) > 32:
                _NORMS.clear()
            _NORMS[key] = projector._norm_cache
    return projector._norm_cache


class _Batched(LinearOperator):
    """``op`` with the bins as an explicit leading axis: domain (bins, *op.domain_shape)."""

    def __init__(self, op: LinearOperator, bins: int) -> None:
        self.op = op
        self.domain_shape = (bins, *op.domain_shape)
        self.range_shape = (bins, *op.range_shape)
        self.device = op.device

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.op.forward(x)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        return self.op.adjoint(y)

    def norm(self, iterations: int = 50, seed: int = 0) -> float:
        return GRADIENT_2D_NORM if isinstance(self.op, Gradient2D) else projector_norm(self.op)


def _snapshot(x: torch.Tensor) -> Callable[[], torch.Tensor]:
    return lambda: x


def sirt_bins(
    projector: LinearOperator,
    sinograms: torch.Tensor,
    iterations: int,
    nonneg: bool = True,
    callback: Callback | None = None,
) -> ReconResult:
    """SIRT on every bin at once: x += C A^T R (p - A x), R, C the inverse row and column sums."""
    bins = sinograms.shape[0]
    ones_image = torch.ones(projector.domain_shape, device=sinograms.device)
    ones_data = torch.ones(projector.range_shape, device=sinograms.device)
    row = projector.forward(ones_image)
    col = projector.adjoint(ones_data)
    inv_row = torch.where(row > 1e-6, 1.0 / row.clamp_min(1e-6), torch.zeros_like(row))
    inv_col = torch.where(col > 1e-6, 1.0 / col.clamp_min(1e-6), torch.zeros_like(col))
    x = torch.zeros((bins, *projector.domain_shape), device=sinograms.device)
    records = []
    norm_p = float(torch.linalg.vector_norm(sinograms)) or 1.0
    for it in range(1, iterations + 1):
        residual = sinograms - projector.forward(x)
        x = x + inv_col * projector.adjoint(inv_row * residual)
        if nonneg:
            x.clamp_(min=0.0)
        rel = float(torch.linalg.vector_norm(residual)) / norm_p
        records.append({"iteration": it, "residual": rel})
        state = IterationState(
            it, iterations, {"residual": rel}, estimate=_snapshot(x), stage="sirt"
        )
        if notify(callback, state):
            break
    return ReconResult(image=x, convergence=records)


def reconstruct_bins(
    projector: LinearOperator,
    gradient: LinearOperator,
    sinograms: torch.Tensor,
    *,
    method: str = "linf_vtv",
    lam: float = 30.0,
    iterations: int | None = None,
    tol: float = 1e-4,
    nonneg: bool = True,
    x0: torch.Tensor | None = None,
    callback: Callback | None = None,
    engine: str = "auto",
    steps: str | None = None,
) -> ReconResult:
    """Reconstruct all bins (sinograms (bins, *range)) -> image (bins, *domain) in attenuation per unit.

    PDHG on K = (A, D), f = (lam/2 ||. - p||^2, R), g = indicator(u >= 0).
    Stops after ``iterations`` (default: paper D Table 1) or when the relative primal and dual
    residuals (the engine's, the analogue of eq. 19-20) both fall below ``tol``.

    ``engine``: ``"fused"`` runs the numba kernels of ``fastpdhg`` (CPU, sparse-matrix 2D
    projectors: one pass per operator block, bins innermost), ``"generic"`` the foundation's
    PDHG engine; ``"auto"`` picks fused where it applies. ``steps``: ``"diagonal"`` (the fused
    default: Pock-Chambolle diagonal preconditioning with the primal/dual balance rule of
    ``fused_balance``) or ``"scalar"`` (paper D Algorithm 1; the generic engine's only choice).
    """
    if method not in METHODS:
        raise ValueError(f"unknown regularizer {method!r}; known: {', '.join(METHODS)}")
    if sinograms.ndim != 1 + len(projector.range_shape) or tuple(sinograms.shape[1:]) != tuple(
        projector.range_shape
    ):
        raise ValueError(
            f"sinograms of shape {tuple(sinograms.shape)} do not match (bins, *{tuple(projector.range_shape)})"
        )
    if not lam > 0:
        raise ValueError(f"lambda must be positive, got {lam!r}")
    num_angles = int(projector.range_shape[0])
    n_iter = default_iterations(method, num_angles) if iterations is None else int(iterations)
    if method == "sirt":
        return sirt_bins(projector, sinograms, n_iter, nonneg=nonneg, callback=callback)
    if engine not in ("auto", "fused", "generic"):
        raise ValueError(f"engine must be 'auto', 'fused' or 'generic', got {engine!r}")
    fusable = fused_applies(projector, sinograms)
    if engine == "fused" and not fusable:
        raise ValueError("the fused engine needs a 2D sparse-matrix projector on the CPU")
    if engine != "generic" and fusable:
        return _reconstruct_fused(
            projector, sinograms, method, lam, n_iter, tol, nonneg, x0, callback, steps
        )
    if steps not in (None, "scalar"):
        raise ValueError("the generic engine uses Algorithm 1's scalar steps only")
    bins = int(sinograms.shape[0])
    norm_a, norm_d = projector_norm(projector), GRADIENT_2D_NORM
    K = BlockOperator([_Batched(projector, bins), _Batched(gradient, bins)])  # noqa: N806
    f = BlockFunction([L2Data(sinograms, weight=lam), REGULARIZERS[method](weight=1.0)])
    g: ConvexFunction = NonNegative() if nonneg else ZeroFunction()
    # Algorithm 1's steps: tau = 1/(||A|| + ||D||), sigma_1 = 1/||A||, sigma_2 = 1/||D||, which
    # satisfy tau * (sigma_1 ||A||^2 + sigma_2 ||D||^2) = 1.
    tau = 1.0 / (norm_a + norm_d)
    sigma = (1.0 / norm_a, 1.0 / norm_d)
    return pdhg(
        K,
        f,
        g,
        x0=x0,
        iterations=n_iter,
        tau=tau,
        sigma=sigma,
        tol=tol,
        callback=callback,
        stage=method,
    )


def fused_applies(projector: LinearOperator, sinograms: torch.Tensor) -> bool:
    """True when the fused CPU kernels can run: a 2D sparse-matrix projector on the CPU."""
    return (
        isinstance(projector, SparseProjector)
        and projector.device.type == "cpu"
        and len(projector.domain_shape) == 2
        and sinograms.device.type == "cpu"
    )


BALANCE_WARM_START = 5  # SIRT iterations of the warm start (also used for the balance rule)
BALANCE_FACTOR = 10.0


def fused_balance(warm_start: np.ndarray) -> float:
    """Primal/dual step balance of the diagonal PDHG: 10 x the peak of the bin-mean warm start.

    Preconditioned PDHG converges fastest when tau/sigma matches the ratio of the primal to
    the dual variables' sizes; the regulariser's dual lives in the unit ball, so the ratio
    scales with the image's attenuation level. Five SIRT iterations reach ~40 % of the peak
    LAC on these scans; the factor 10 (so ~4x the peak LAC) was the best of 0.5x/1x/2x at
    128^2 and 256^2 (docs/spectral.md). The rule follows the data's units, so it needs no
    tuning per unit system or material set.
    """
    peak = float(np.max(warm_start.mean(axis=-1))) if warm_start.size else 0.0
    return BALANCE_FACTOR * peak if peak > 0 else 1.0


def _reconstruct_fused(
    projector: LinearOperator,
    sinograms: torch.Tensor,
    method: str,
    lam: float,
    n_iter: int,
    tol: float,
    nonneg: bool,
    x0: torch.Tensor | None,
    callback: Callback | None,
    steps: str | None,
) -> ReconResult:
    from algorithms.spectral import fastpdhg

    fastpdhg.threads()
    op = fastpdhg.FastOperator.for_projector(projector)
    bins = int(sinograms.shape[0])
    p = np.ascontiguousarray(sinograms.detach().to(torch.float32).numpy().reshape(bins, -1).T)
    warm = fastpdhg.sirt(op, p, BALANCE_WARM_START, nonneg=nonneg)
    start = warm if x0 is None else np.moveaxis(x0.detach().cpu().numpy(), 0, -1)
    steps = steps or "diagonal"

    def report(it: int, record: dict[str, float], u: np.ndarray) -> bool:
        if callback is None:
            return False
        state = IterationState(
            it,
            n_iter,
            {k: v for k, v in record.items() if k != "iteration"},
            estimate=lambda: torch.from_numpy(np.ascontiguousarray(np.moveaxis(u, -1, 0))),
            stage=method,
        )
        return notify(callback, state)

    stopped: list[bool] = []

    def report_and_flag(it: int, record: dict[str, float], u: np.ndarray) -> bool:
        stop = report(it, record, u)
        if stop:
            stopped.append(True)
        return stop

    u, records, _ = fastpdhg.pdhg_spectral(
        op,
        p,
        method=method,
        lam=lam,
        iterations=n_iter,
        tol=tol,
        nonneg=nonneg,
        steps=steps,
        balance=fused_balance(warm) if steps == "diagonal" else 1.0,
        norm_a=projector_norm(projector) if steps == "scalar" else None,
        x0=start,
        callback=report_and_flag,
    )
    image = torch.from_numpy(np.ascontiguousarray(np.moveaxis(u, -1, 0)))
    return ReconResult(image=image, convergence=records, stopped_early=bool(stopped))


def objective_terms(
    projector: LinearOperator,
    gradient: LinearOperator,
    image: torch.Tensor,
    sinograms: torch.Tensor,
    method: str,
) -> tuple[float, float]:
    """(||Au - p||_2, R(Du)) with R the method's norm (TV for SIRT): the L-curve's two axes."""
    residual = float(torch.linalg.vector_norm(projector.forward(image) - sinograms))
    reg = REGULARIZERS["tv" if method == "sirt" else method](weight=1.0)
    return residual, reg.norm_value(gradient.forward(image))


def correlation_per_bin(
    image: np.ndarray | torch.Tensor, truth: np.ndarray | torch.Tensor
) -> np.ndarray:
    """Pearson correlation coefficient r (paper D eq. 25) of each bin with its ground truth."""
    u = np.asarray(
        image.detach().cpu() if isinstance(image, torch.Tensor) else image, dtype=np.float64
    )
    v = np.asarray(
        truth.detach().cpu() if isinstance(truth, torch.Tensor) else truth, dtype=np.float64
    )
    if u.shape != v.shape:
        raise ValueError(f"image {u.shape} and ground truth {v.shape} differ in shape")
    u = u.reshape(u.shape[0], -1)
    v = v.reshape(v.shape[0], -1)
    u = u - u.mean(1, keepdims=True)
    v = v - v.mean(1, keepdims=True)
    denom = np.sqrt((u * u).sum(1) * (v * v).sum(1))
    return np.where(denom > 0, (u * v).sum(1) / np.where(denom > 0, denom, 1.0), 0.0)


def lcurve_corner(residual_norms: list[float], regulariser_norms: list[float]) -> int:
    """Index of the L-curve's corner (paper D §3.5, linear-linear axes).

    Both axes are scaled to [0, 1]; the corner is the point farthest from the chord joining the
    curve's end points (the "triangle" rule, robust to the few noisy points a lambda sweep gives).
    """
    r = np.asarray(residual_norms, dtype=np.float64)
    s = np.asarray(regulariser_norms, dtype=np.float64)
    if r.size != s.size or r.size < 3:
        raise ValueError("the L-curve needs at least three (residual, regulariser) points")
    rn = (r - r.min()) / max(np.ptp(r), 1e-30)
    sn = (s - s.min()) / max(np.ptp(s), 1e-30)
    order = np.argsort(rn)
    pts = np.stack([rn[order], sn[order]], axis=1)
    start, end = pts[0], pts[-1]
    chord = end - start
    length = np.hypot(*chord)
    if length == 0:
        return int(order[0])
    distance = (
        np.abs(chord[0] * (pts[:, 1] - start[1]) - chord[1] * (pts[:, 0] - start[0])) / length
    )
    return int(order[int(np.argmax(distance))])


def device_of(name: str) -> torch.device:
    """Resolve a device name (``"cpu"`` or ``"cuda"``)."""
    return resolve_device(name)
