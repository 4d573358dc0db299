"""Chambolle-Pock primal-dual hybrid gradient (PDHG), written once over operators and functions.

Solves min_x f(K x) + g(x) through the saddle point min_x max_y <K x, y> - f*(y) + g(x)
(thesis eq. 3.5-3.7). One iteration (eq. 3.8-3.11, in the dual-first order of Chambolle & Pock 2011):

    y+    = prox_{sigma f*}(y + sigma K xbar)
    x+    = prox_{tau g}(x - tau K^T y+)
    xbar+ = x+ + theta (x+ - x)

with sigma tau ||K||^2 <= 1 (||K|| by the power method). Stopping uses the primal and dual residuals
of Goldstein et al. (2015), which vanish exactly at a saddle point:

    P = (x - x+) / tau                         in  dg(x+) + K^T y+
    D = (y - y+) / sigma + K (xbar - x)        in  df*(y+) - K x

each divided by the size of its terms, so ``tol`` is relative. With ``adaptive=True`` the ratio
tau / sigma is rebalanced from these residuals (Goldstein, Li & Yuan 2015) at fixed tau * sigma. K x is carried along by linearity
(K xbar = (1 + theta) K x+ - theta K x), so an iteration costs one forward and one adjoint of K; the
objective f(K x) + g(x) is therefore reported at the primal iterate entering the iteration.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from algorithms.operators.base import LinearOperator
from algorithms.progress import Callback
from algorithms.recon.functions import BlockFunction, ConvexFunction, Variable
from algorithms.recon.result import IterationReporter, ReconResult


class BlockOperator:
    """K x = (K_1 x, ..., K_m x) for operators sharing one domain; K^T (y_1..y_m) = sum K_i^T y_i."""

    def __init__(self, operators: Sequence[LinearOperator]) -> None:
        if len(operators) == 0:
            raise ValueError("BlockOperator needs at least one operator")
        shapes = {tuple(op.domain_shape) for op in operators}
        if len(shapes) != 1:
            raise ValueError(f"BlockOperator operators disagree on the domain shape: {shapes}")
        self.operators = tuple(operators)
        self.domain_shape: tuple[int, ...] = tuple(operators[0].domain_shape)
        self.range_shapes = tuple(tuple(op.range_shape) for op in operators)
        self.device = operators[0].device
        self._norm_cache: float | None = None

    def __len__(self) -> int:
        return len(self.operators)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(op.forward(x) for op in self.operators)

    def adjoint(self, y: Variable) -> torch.Tensor:
        if not isinstance(y, tuple) or len(y) != len(self.operators):
            raise ValueError(
                f"BlockOperator adjoint needs a tuple of {len(self.operators)} tensors"
            )
        out = self.operators[0].adjoint(y[0])
        for op, block in zip(self.operators[1:], y[1:], strict=True):
            out = out + op.adjoint(block)
        return out

    def norm(self, iterations: int = 50, seed: int = 0) -> float:
        """||K|| = sqrt(||sum K_i^T K_i||) by power iteration (cached)."""
        if self._norm_cache is None:
            gen = torch.Generator(device="cpu").manual_seed(seed)
            x = torch.rand(self.domain_shape, generator=gen, dtype=torch.float32).to(self.device)
            x /= torch.linalg.vector_norm(x)
            value = 0.0
            for _ in range(iterations):
                z = self.adjoint(self.forward(x))
                n = float(torch.linalg.vector_norm(z))
                if n == 0.0:
                    break
                value, x = n, z / n
            self._norm_cache = math.sqrt(value)
        return self._norm_cache


Operator = LinearOperator | BlockOperator
DualFunction = ConvexFunction | BlockFunction


def _blocks(v: Variable) -> tuple[torch.Tensor, ...]:
    return v if isinstance(v, tuple) else (v,)


def _pack(blocks: Sequence[torch.Tensor], like: Variable) -> Variable:
    return tuple(blocks) if isinstance(like, tuple) else blocks[0]


def _sq(v: Variable) -> float:
    return sum(float(torch.sum(b * b)) for b in _blocks(v))


def pdhg(
    K: Operator,  # noqa: N803 - the operator's name in every paper
    f: DualFunction,
    g: ConvexFunction,
    *,
    x0: torch.Tensor | None = None,
    iterations: int = 500,
    tau: float | None = None,
    sigma: float | Sequence[float] | None = None,
    theta: float = 1.0,
    tol: float = 1e-5,
    adaptive: bool = False,
    callback: Callback | None = None,
    stage: str = "pdhg",
) -> ReconResult:
    """Minimise f(K x) + g(x) by Chambolle-Pock PDHG (see the module docstring for the update).

    ``K``: a ``LinearOperator`` or ``BlockOperator``; ``f``: a ``ConvexFunction`` (or a
    ``BlockFunction`` matching the blocks of K); ``g``: the primal function (``NonNegative()`` for
    attenuation). ``tau``/``sigma`` default to 1/||K||; ``sigma`` may be one value per block (then
    convergence needs tau ||diag(sqrt(sigma_i)) K||^2 <= 1, the caller's responsibility). Stops after
    ``iterations``, when both relative residuals fall under ``tol`` (tol <= 0 disables this), or when
    the callback returns True. ``adaptive``: rebalance tau/sigma from the residuals (Goldstein, Li
    & Yuan 2015: when P > 1.5 D, tau /= 1 - a and sigma *= 1 - a, and vice versa, a = 0.5 * 0.95^k),
    which removes most of the sensitivity to the primal/dual scaling. Convergence records: objective, residual (the larger of the two
    relative residuals), primal_residual, dual_residual.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if isinstance(K, BlockOperator) != isinstance(f, BlockFunction):
        raise TypeError("pass a BlockFunction with a BlockOperator (and plain ones together)")
    if isinstance(K, BlockOperator) and isinstance(f, BlockFunction) and len(K) != len(f):
        raise ValueError(f"BlockOperator has {len(K)} blocks but BlockFunction has {len(f)}")
    if tau is None or sigma is None:
        k_norm = K.norm()
        if k_norm <= 0:
            raise ValueError("the operator norm is zero; nothing to reconstruct")
        tau = 1.0 / k_norm if tau is None else tau
        sigma = 1.0 / k_norm if sigma is None else sigma
    n_blocks = len(K) if isinstance(K, BlockOperator) else 1
    sigmas = (
        (float(sigma),) * n_blocks if isinstance(sigma, int | float) else tuple(map(float, sigma))
    )
    if len(sigmas) != n_blocks:
        raise ValueError(f"{len(sigmas)} dual step sizes for {n_blocks} blocks")
    sigma_arg: float | tuple[float, ...] = sigmas if n_blocks > 1 else sigmas[0]

    x = (
        torch.zeros(K.domain_shape, dtype=torch.float32, device=K.device)
        if x0 is None
        else x0.to(device=K.device, dtype=torch.float32).clone()
    )
    x = g.prox(x, tau)  # start feasible (e.g. non-negative)
    x_bar = x
    kx: Variable = K.forward(x)
    y: Variable = _pack([torch.zeros_like(b) for b in _blocks(kx)], kx)
    kx_bar = kx
    reporter = IterationReporter(callback, iterations, stage=stage)
    stopped = False
    alpha = 0.5  # adaptive step: the shrinking adaptation strength

    for it in range(1, iterations + 1):
        if it > 1:
            kx_bar = K.forward(x_bar)
            # K x (entering this iteration) from K xbar = (1 + theta) K x - theta K x_prev
            kx = _pack(
                [
                    (kb + theta * kp) / (1.0 + theta)
                    for kb, kp in zip(_blocks(kx_bar), _blocks(kx), strict=True)
                ],
                kx,
            )
        objective = f.value(kx) + g.value(x)  # type: ignore[arg-type]

        shifted = _pack(
            [yb + s * kb for yb, kb, s in zip(_blocks(y), _blocks(kx_bar), sigmas, strict=True)], y
        )
        y_new = f.prox_conjugate(shifted, sigma_arg)  # type: ignore[arg-type]
        kty = K.adjoint(y_new)  # type: ignore[arg-type]
        x_new = g.prox(x - tau * kty, tau)

        # residuals (see module docstring); K(xbar - x) uses the carried K x
        p_res = math.sqrt(float(torch.sum((x - x_new) ** 2))) / tau
        p_scale = math.sqrt(float(torch.sum(x_new**2))) / tau + math.sqrt(float(torch.sum(kty**2)))
        d_sq, d_scale_y = 0.0, 0.0
        for yb, ynb, kb, kxb, s in zip(
            _blocks(y), _blocks(y_new), _blocks(kx_bar), _blocks(kx), sigmas, strict=True
        ):
            d_sq += float(torch.sum(((yb - ynb) / s + (kb - kxb)) ** 2))
            d_scale_y += float(torch.sum(ynb**2)) / (s * s)
        d_scale = math.sqrt(d_scale_y) + math.sqrt(_sq(kx))
        primal_residual = p_res / max(p_scale, 1e-30)
        dual_residual = math.sqrt(d_sq) / max(d_scale, 1e-30)

        if adaptive:  # Goldstein et al. 2015: balance the residuals, keeping tau * sigma fixed
            d_res = math.sqrt(d_sq)
            if p_res > 1.5 * d_res:
                tau, sigmas = tau / (1.0 - alpha), tuple(v * (1.0 - alpha) for v in sigmas)
                alpha *= 0.95
            elif d_res > 1.5 * p_res:
                tau, sigmas = tau * (1.0 - alpha), tuple(v / (1.0 - alpha) for v in sigmas)
                alpha *= 0.95
            sigma_arg = sigmas if n_blocks > 1 else sigmas[0]

        x_bar = x_new + theta * (x_new - x)
        x, y = x_new, y_new
        current = x
        if reporter.report(
            it,
            {
                "objective": objective,
                "residual": max(primal_residual, dual_residual),
                "primal_residual": primal_residual,
                "dual_residual": dual_residual,
            },
            estimate=lambda current=current: current,  # type: ignore[misc]
        ):
            stopped = True
            break
        if tol > 0 and primal_residual < tol and dual_residual < tol:
            break
    return ReconResult(image=x, convergence=reporter.records, stopped_early=stopped)
