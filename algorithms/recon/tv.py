"""Isotropic total-variation reconstruction with non-negativity, solved by PDHG.

    min_x  1/2 ||A x - y||^2 + lam * sum_pixels |D x|_2  +  i_{x >= 0}(x)

with D the forward-difference gradient (Neumann). For PDHG the gradient block is rescaled to the
projector's norm, K = [A; c D] with c = ||A|| / ||D||, and the L21 weight becomes lam / c: the
problem is unchanged but both dual blocks see comparable step sizes, which converges much faster
than the unscaled stack when ||A|| >> ||D|| (tomography: ||A|| ~ sqrt(angles * pixels)).
"""

from __future__ import annotations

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


def tv(
    op: LinearOperator,
    y: torch.Tensor,
    lam: float,
    *,
    iterations: int = 300,
    nonneg: bool = True,
    x0: torch.Tensor | None = None,
    tol: float = 1e-5,
    callback: Callback | None = None,
) -> ReconResult:
    """TV-regularised least squares (isotropic TV, optional x >= 0) by Chambolle-Pock PDHG.

    ``op``: the projector A (domain (ny, nx) or (nz, ny, nx)); ``y``: data of A's range shape;
    ``lam``: TV weight in the units of the unnormalised objective above (scales with the data's
    magnitude times the number of rays per pixel; see docs/algorithms.md for tuned values).
    Step sizes sigma = tau = 1 / ||K|| from power-method norms; stops on the PDHG residuals.
    """
    if lam < 0:
        raise ValueError(f"lam must be >= 0, got {lam}")
    data = y.to(device=op.device, dtype=torch.float32)
    if tuple(data.shape) != tuple(op.range_shape):
        raise ValueError(f"data shape {tuple(data.shape)} != operator range {op.range_shape}")
    grad = gradient_for(tuple(op.domain_shape), device=op.device)
    a_norm, d_norm = op.norm(), grad.norm()
    c = a_norm / d_norm if a_norm > 0 else 1.0
    K = BlockOperator([op, _Scaled(grad, c)])  # noqa: N806
    f = BlockFunction([L2Data(data), L21Norm(weight=lam / c)])
    g: ConvexFunction = NonNegative() if nonneg else ZeroFunction()
    return pdhg(K, f, g, x0=x0, iterations=iterations, tol=tol, callback=callback, stage="tv")
