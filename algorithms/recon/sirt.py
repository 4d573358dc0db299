"""SIRT (simultaneous iterative reconstruction technique) with row- and column-sum weights."""

from __future__ import annotations

import torch

from algorithms.operators.base import LinearOperator
from algorithms.progress import Callback
from algorithms.recon.result import IterationReporter, ReconResult, norm


def inverse_sums(op: LinearOperator) -> tuple[torch.Tensor, torch.Tensor]:
    """R = 1 / (A 1) (per ray) and C = 1 / (A^T 1) (per voxel), zero where the sum vanishes."""
    ones_x = torch.ones(op.domain_shape, dtype=torch.float32, device=op.device)
    ones_y = torch.ones(op.range_shape, dtype=torch.float32, device=op.device)
    return safe_inverse(op.forward(ones_x)), safe_inverse(op.adjoint(ones_y))


def safe_inverse(t: torch.Tensor) -> torch.Tensor:
    """1 / t where t is clearly positive, 0 elsewhere (rays missing the volume, unseen voxels)."""
    tiny = 1e-6 * float(t.abs().max()) if t.numel() else 0.0
    return torch.where(t > tiny, 1.0 / torch.clamp(t, min=1e-30), torch.zeros_like(t))


def sirt(
    op: LinearOperator,
    y: torch.Tensor,
    iterations: int = 100,
    relaxation: float = 1.0,
    x0: torch.Tensor | None = None,
    nonneg: bool = True,
    callback: Callback | None = None,
) -> ReconResult:
    """x <- x + relaxation * C A^T R (y - A x), then max(x, 0) when ``nonneg``.

    R and C are the inverse row and column sums of A (Gregor & Benson 2008), so any relaxation in
    (0, 2) converges (without the constraint, to the R-weighted least-squares solution). Records per
    iteration k: ``residual`` = ||y - A x_k|| of the iterate it produced (the next update needs A x_k
    anyway, so only the last costs an extra projection) and ``objective`` = residual^2 / 2.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if not 0.0 < relaxation < 2.0:
        raise ValueError(f"relaxation must lie in (0, 2), got {relaxation}")
    data = y.to(device=op.device, dtype=torch.float32)
    r_inv, c_inv = inverse_sums(op)
    x = (
        torch.zeros(op.domain_shape, dtype=torch.float32, device=op.device)
        if x0 is None
        else x0.to(device=op.device, dtype=torch.float32).clone()
    )
    reporter = IterationReporter(callback, iterations, stage="sirt")
    data_norm = max(norm(data), 1e-30)
    stopped = False
    residual = data - op.forward(x)
    for it in range(1, iterations + 1):
        x = x + relaxation * c_inv * op.adjoint(r_inv * residual)
        if nonneg:
            x = torch.clamp(x, min=0.0)
        # the residual of the new iterate: reported with it, and the next update's input
        residual = data - op.forward(x)
        res_norm = norm(residual)
        current = x
        if reporter.report(
            it,
            {
                "residual": res_norm,
                "relative_residual": res_norm / data_norm,
                "objective": 0.5 * res_norm**2,
            },
            estimate=lambda current=current: current,  # type: ignore[misc]
        ):
            stopped = True
            break
    return ReconResult(image=x, convergence=reporter.records, stopped_early=stopped)
