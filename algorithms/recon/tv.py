"""Isotropic total-variation reconstruction with non-negativity, solved by PDHG.

    min_x  1/2 ||A x - y||^2 + lam * sum_pixels |D x|_2  +  i_{x >= 0}(x)

with D the forward-difference gradient (Neumann). For PDHG the gradient block is rescaled to the
projector's norm, K = [A; c D] with c = ||A|| / ||D||, and the L21 weight becomes lam / c: the
problem is unchanged but both dual blocks see comparable step sizes, which converges much faster
than the unscaled stack when ||A|| >> ||D|| (tomography: ||A|| ~ sqrt(angles * pixels)).
"""

from __future__ import annotations

import math

import torch

from algorithms.operators.base import LinearOperator
from algorithms.operators.gradient import gradient_for
from algorithms.progress import Callback
from algorithms.recon.functions import (
    BlockFunction,
    ConvexFunction,
    L2Data,
    L21Norm,
    NonNegative,
    ZeroFunction,
)
from algorithms.recon.pdhg import BlockOperator, pdhg
from algorithms.recon.result import ReconResult


class _Scaled(LinearOperator):
    """c * A (c > 0) without copying A."""

    def __init__(self, op: LinearOperator, scale: float) -> None:
        self.op, self.scale = op, float(scale)
        self.domain_shape, self.range_shape, self.device = (
            op.domain_shape,
            op.range_shape,
            op.device,
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.scale * self.op.forward(x)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        return self.scale * self.op.adjoint(y)


STEP_RATIO_GAIN = 8.0  # tuned on Shepp-Logan and foam, 12-180 angles (docs/algorithms.md)


def _scale_ratio(op: LinearOperator, data: torch.Tensor, k_norm: float) -> float:
    """||K|| ||x1|| / ||y||, x1 one steepest-descent step from 0: the dual/primal size ratio.

    PDHG converges fastest when sigma / tau matches ||y*|| / ||x*|| (Chambolle & Pock 2011); this
    estimate is invariant to the units of the data and of the image, so one gain fits all.
    """
    aty = op.adjoint(data)
    a_aty = op.forward(aty)
    denom = float(torch.sum(a_aty * a_aty))
    y_norm = float(torch.linalg.vector_norm(data))
    if denom == 0.0 or y_norm == 0.0:
        return 1.0
    x1_norm = float(torch.linalg.vector_norm(aty)) * float(torch.sum(aty * aty)) / denom
    return max(k_norm * x1_norm / y_norm, 1e-6)


def tv(
    op: LinearOperator,
    y: torch.Tensor,
    lam: float,
    *,
    iterations: int = 300,
    nonneg: bool = True,
    x0: torch.Tensor | None = None,
    tol: float = 1e-5,
    step_ratio: float | None = None,
    length_scale: float = 1.0,
    adaptive: bool = False,
    callback: Callback | None = None,
) -> ReconResult:
    """TV-regularised least squares (isotropic TV, optional x >= 0) by Chambolle-Pock PDHG.

    ``op``: the projector A (domain (ny, nx) or (nz, ny, nx)); ``y``: data of A's range shape;
    ``lam``: TV weight in the units of the unnormalised objective above (scales with the data's
    magnitude times the number of rays per pixel; see docs/algorithms.md for tuned values).
    Step sizes: tau = 1 / (||K|| rho), sigma = rho / ||K|| with ||K|| <= sqrt(2) ||A|| (power
    method) and rho = ``step_ratio`` (default: STEP_RATIO_GAIN times a unit-free estimate of the
    dual/primal size ratio, times ``length_scale``); ``adaptive`` rebalances rho from the
    residuals instead. Stops on the relative PDHG residuals (``tol``) or after ``iterations``.

    ``length_scale``: the voxel size in the geometry's length unit. A scales with it while D
    (per pixel) does not; multiplying rho by it makes the iterates of the same physical problem
    written in mm or in cm identical (A -> vA, x -> x/v: tau -> tau/v^2, sigma unchanged).
    """
    if lam < 0:
        raise ValueError(f"lam must be >= 0, got {lam}")
    data = y.to(device=op.device, dtype=torch.float32)
    if tuple(data.shape) != tuple(op.range_shape):
        raise ValueError(f"data shape {tuple(data.shape)} != operator range {op.range_shape}")
    grad = gradient_for(tuple(op.domain_shape), device=op.device)
    a_norm, d_norm = op.norm(), grad.norm()
    if not a_norm > 0:
        raise ValueError("the projector is zero: no ray of the geometry crosses the volume grid")
    c = a_norm / d_norm if d_norm > 0 else 1.0  # a 1-pixel grid has no gradient to weigh
    K = BlockOperator([op, _Scaled(grad, c)])  # noqa: N806
    f = BlockFunction([L2Data(data), L21Norm(weight=lam / c)])
    g: ConvexFunction = NonNegative() if nonneg else ZeroFunction()
    # ||K||^2 <= ||A||^2 + ||c D||^2 = 2 ||A||^2: a safe bound that spares a power method on K
    k_norm = math.sqrt(2.0) * a_norm
    if step_ratio is None:
        step_ratio = STEP_RATIO_GAIN * _scale_ratio(op, data, k_norm) * float(length_scale)
    tau = 1.0 / (k_norm * step_ratio)
    sigma = step_ratio / k_norm
    return pdhg(
        K,
        f,
        g,
        x0=x0,
        iterations=iterations,
        tau=tau,
        sigma=sigma,
        tol=tol,
        adaptive=adaptive,
        callback=callback,
        stage="tv",
    )
