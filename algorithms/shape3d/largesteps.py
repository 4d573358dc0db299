""" "Large steps" preconditioning (Nicolet et al. 2021): optimise u = (I + lambda L) x instead of x.

The gradient with respect to u is (I + lambda L)^-1 times the gradient with respect to x, a
smoothed (Sobolev) descent direction that lets vertices move far per step without tangling. L is
the combinatorial Laplacian (degree - adjacency) of the mesh; M = I + lambda L is sparse,
symmetric positive definite, and factorised once per (re)meshing with SciPy's sparse LU (the
``largesteps`` package hard-codes CUDA for this, so we build it ourselves).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch


class SmoothingSystem:
    """M = I + lambda L for one mesh, with a cached factorisation; ``solve`` is differentiable."""

    def __init__(self, edges: np.ndarray, num_vertices: int, lam: float) -> None:
        e = np.asarray(edges, dtype=np.int64)
        n = int(num_vertices)
        ones = np.ones(len(e))
        adj = sp.coo_matrix(
            (
                np.concatenate([ones, ones]),
                (np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]])),
            ),
            shape=(n, n),
        ).tocsr()
        deg = np.asarray(adj.sum(axis=1)).ravel()
        lap = sp.diags(deg) - adj
        self.matrix = (sp.identity(n) + float(lam) * lap).tocsc()
        self._solve = spla.factorized(self.matrix)

    def to_u(self, x: torch.Tensor) -> torch.Tensor:
        """u = M x (no gradient: the change of variables at a remesh)."""
        xn = x.detach().cpu().double().numpy()
        return torch.as_tensor(self.matrix @ xn, dtype=x.dtype, device=x.device)

    def solve(self, u: torch.Tensor) -> torch.Tensor:
        """x = M^-1 u, with the adjoint solve in the backward (M is symmetric)."""
        return _Solve.apply(u, self)


class _Solve(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u, system):  # noqa: ANN001, ANN205
        ctx.system = system
        x = np.column_stack([system._solve(c) for c in u.detach().cpu().double().numpy().T])
        return torch.as_tensor(x, dtype=u.dtype, device=u.device)

    @staticmethod
    def backward(ctx, grad_x):  # noqa: ANN001, ANN205
        system = ctx.system
        g = np.column_stack([system._solve(c) for c in grad_x.detach().cpu().double().numpy().T])
        return torch.as_tensor(g, dtype=grad_x.dtype, device=grad_x.device), None


class AdamUniform(torch.optim.Optimizer):
    """Adam with one second-moment scale per tensor (its maximum), as Nicolet et al. recommend.

    A uniform scale keeps the preconditioned direction intact (per-entry scaling would undo it).
    """

    def __init__(
        self, params, lr: float = 0.01, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8
    ) -> None:  # noqa: ANN001
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps})

    @torch.no_grad()
    def step(self, closure=None):  # noqa: ANN001, ANN201
        for group in self.param_groups:
            b1, b2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state[p]
                if not state:
                    state["step"] = 0
                    state["m"] = torch.zeros_like(p)
                    state["v"] = torch.zeros_like(p)
                state["step"] += 1
                t = state["step"]
                state["m"].mul_(b1).add_(p.grad, alpha=1 - b1)
                state["v"].mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
                m_hat = state["m"] / (1 - b1**t)
                v_hat = state["v"].max() / (1 - b2**t)
                p.add_(m_hat / (v_hat.sqrt() + group["eps"]), alpha=-group["lr"])
        return None
