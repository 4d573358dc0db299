"""CGLS: conjugate gradients on the normal equations A^T A x = A^T y."""

from __future__ import annotations

import torch

from algorithms.operators.base import LinearOperator
from algorithms.progress import Callback
from algorithms.recon.result import IterationReporter, ReconResult, norm


def cgls(
    op: LinearOperator,
    y: torch.Tensor,
    iterations: int = 20,
    x0: torch.Tensor | None = None,
    tol: float = 0.0,
    callback: Callback | None = None,
) -> ReconResult:
    """Least squares min ||A x - y|| by CGLS (Hestenes & Stiefel; Bjorck 1996, alg. 7.4.1).

        q = A p;  alpha = |s|^2 / |q|^2;  x += alpha p;  r -= alpha q;
        s = A^T r;  beta = |s_new|^2 / |s|^2;  p = s + beta p

    The iteration count is the regulariser (semi-convergence: stop early on noisy data). Records
    ``residual`` = ||y - A x|| after the update, ``objective`` = residual^2 / 2 and
    ``normal_residual`` = ||A^T (y - A x)||; stops early when normal_residual / its start < ``tol``.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    data = y.to(device=op.device, dtype=torch.float32)
    if x0 is None:
        x = torch.zeros(op.domain_shape, dtype=torch.float32, device=op.device)
        r = data.clone()
    else:
        x = x0.to(device=op.device, dtype=torch.float32).clone()
        r = data - op.forward(x)
    s = op.adjoint(r)
    p = s.clone()
    gamma = float(torch.sum(s * s))
    gamma0 = gamma
    reporter = IterationReporter(callback, iterations, stage="cgls")
    data_norm = max(norm(data), 1e-30)
    stopped = False
    for it in range(1, iterations + 1):
        if gamma == 0.0:
            break  # exact solution reached
        q = op.forward(p)
        qq = float(torch.sum(q * q))
        if qq == 0.0:
            break
        alpha = gamma / qq
        x = x + alpha * p
        r = r - alpha * q
        s = op.adjoint(r)
        gamma_new = float(torch.sum(s * s))
        p = s + (gamma_new / gamma) * p
        gamma = gamma_new
        res_norm = norm(r)
        current = x
        if reporter.report(
            it,
            {
                "residual": res_norm,
                "relative_residual": res_norm / data_norm,
                "objective": 0.5 * res_norm**2,
                "normal_residual": gamma**0.5,
            },
            estimate=lambda current=current: current,  # type: ignore[misc]
        ):
            stopped = True
            break
        if tol > 0 and gamma <= (tol**2) * gamma0:
            break
    return ReconResult(image=x, convergence=reporter.records, stopped_early=stopped)
