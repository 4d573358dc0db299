"""Spectral regularisers as convex functions of the stacked gradient: L-inf VTV, TNV and channel-wise TV.

Each acts on z = D u of shape (bins, 2, ny, nx) (Gradient2D applied per bin) and is a norm
scaled by ``weight``; PDHG needs the prox of its conjugate, the projection onto the dual ball:
- L-inf VTV (paper D eq. 4, ||.||_{inf,1,1}): dual ball = l1 ball over bins per pixel and
  direction (eq. 18); exact projection by Michelot's finite algorithm (the sort-free cousin of
  Duchi et al. 2008), vectorised and applied only where the l1 norm exceeds the radius.
- TNV (eq. 3, nuclear norm of each pixel's 2 x N Jacobian): dual ball = spectral-norm ball;
  singular values from the closed-form eigenvalues of the 2 x 2 Gram matrix J J^T.
- TV (eq. 2): per bin and pixel, the 2-vector projected onto the l2 ball.
"""

from __future__ import annotations

import torch

from algorithms.recon.functions import ConvexFunction


def project_l1_ball(v: torch.Tensor, radius: float, dim: int = 0) -> torch.Tensor:
    """Euclidean projection of every vector along ``dim`` onto {||x||_1 <= radius}.

    Michelot's algorithm: the soft threshold t solves sum_i max(|v_i| - t, 0) = radius; start
    from t = (||v||_1 - r)/N and repeatedly recompute it over the entries above t (t only grows,
    and the active set shrinks to the exact one in at most N passes). Vectors already inside
    the ball get t = 0 and pass unchanged.
    """
    magnitude = v.abs()
    n = v.shape[dim]
    l1 = magnitude.sum(dim, keepdim=True)
    outside = l1 > radius
    if not bool(outside.any()):
        return v.clone()
    inside_mask = outside.to(v.dtype)  # 1 where the vector needs projecting
    threshold = inside_mask * (l1 - radius) / n
    count = torch.full_like(l1, float(n))
    for _ in range(n):
        active = (magnitude > threshold).to(v.dtype)  # float masks: much faster than torch.where
        new_count = active.sum(dim, keepdim=True)
        total = (magnitude * active).sum(dim, keepdim=True)
        threshold = inside_mask * (total - radius) / new_count.clamp_min(1.0)
        if torch.equal(new_count, count):
            break
        count = new_count
    return torch.sign(v) * torch.clamp_min(magnitude - threshold, 0.0)


def _gram_projector(jac: torch.Tensor, radius: float) -> torch.Tensor:
    """2 x 2 matrices P (per pixel) with P J = J with singular values clipped at ``radius``.

    jac: (bins, 2, ...). J J^T = [[a, b], [b, d]]; eigenvalues m +- h with m = (a+d)/2,
    h = sqrt(((a-d)/2)^2 + b^2); J = U S V^T so U diag(min(1, r/s)) U^T J clips S.
    """
    gy, gx = jac[:, 0], jac[:, 1]
    a = (gy * gy).sum(0)
    d = (gx * gx).sum(0)
    b = (gy * gx).sum(0)
    mean = 0.5 * (a + d)
    half = torch.sqrt((0.5 * (a - d)) ** 2 + b * b)
    s1 = torch.sqrt(torch.clamp_min(mean + half, 0.0))
    s2 = torch.sqrt(torch.clamp_min(mean - half, 0.0))
    f1 = torch.where(s1 > radius, radius / s1.clamp_min(1e-30), torch.ones_like(s1))
    f2 = torch.where(s2 > radius, radius / s2.clamp_min(1e-30), torch.ones_like(s2))
    # Unit eigenvector of the larger eigenvalue: (b, lambda1 - a), or (lambda1 - d, b); pick the
    # better-conditioned one; where J J^T is a multiple of I any basis works (f1 == f2 there).
    l1 = mean + half
    e1y, e1x = b, l1 - a
    alt_y, alt_x = l1 - d, b
    use_alt = (alt_y * alt_y + alt_x * alt_x) > (e1y * e1y + e1x * e1x)
    e1y = torch.where(use_alt, alt_y, e1y)
    e1x = torch.where(use_alt, alt_x, e1x)
    norm = torch.sqrt(e1y * e1y + e1x * e1x)
    degenerate = norm < 1e-30
    e1y = torch.where(degenerate, torch.ones_like(e1y), e1y / norm.clamp_min(1e-30))
    e1x = torch.where(degenerate, torch.zeros_like(e1x), e1x / norm.clamp_min(1e-30))
    # P = f1 e1 e1^T + f2 e2 e2^T with e2 = (-e1x, e1y)
    pyy = f1 * e1y * e1y + f2 * e1x * e1x
    pxx = f1 * e1x * e1x + f2 * e1y * e1y
    pyx = (f1 - f2) * e1y * e1x
    return torch.stack([torch.stack([pyy, pyx]), torch.stack([pyx, pxx])])


def project_spectral_ball(jac: torch.Tensor, radius: float) -> torch.Tensor:
    """Project each pixel's 2 x N Jacobian (jac: (bins, 2, ...)) onto {||J||_2 <= radius}."""
    p = _gram_projector(jac, radius)
    gy, gx = jac[:, 0], jac[:, 1]
    out_y = p[0, 0] * gy + p[0, 1] * gx
    out_x = p[1, 0] * gy + p[1, 1] * gx
    return torch.stack([out_y, out_x], dim=1)


def nuclear_norms(jac: torch.Tensor) -> torch.Tensor:
    """Per-pixel nuclear norm of the 2 x N Jacobian (closed form from J J^T)."""
    gy, gx = jac[:, 0], jac[:, 1]
    a = (gy * gy).sum(0)
    d = (gx * gx).sum(0)
    b = (gy * gx).sum(0)
    mean = 0.5 * (a + d)
    half = torch.sqrt((0.5 * (a - d)) ** 2 + b * b)
    return torch.sqrt(torch.clamp_min(mean + half, 0.0)) + torch.sqrt(
        torch.clamp_min(mean - half, 0.0)
    )


class _DualBallNorm(ConvexFunction):
    """weight * N(z) for a norm N whose dual ball projection is ``_project``."""

    name = ""

    def __init__(self, weight: float = 1.0) -> None:
        if not weight > 0:
            raise ValueError(f"regulariser weight must be positive, got {weight!r}")
        self.weight = float(weight)

    def _project(self, z: torch.Tensor, radius: float) -> torch.Tensor:
        raise NotImplementedError

    def norm_value(self, z: torch.Tensor) -> float:
        raise NotImplementedError

    def value(self, z: torch.Tensor) -> float:
        return self.weight * self.norm_value(z)

    def prox_conjugate(self, y: torch.Tensor, sigma: float) -> torch.Tensor:
        # f* is the indicator of the dual ball of radius ``weight``: its prox is the projection.
        return self._project(y, self.weight)

    def prox(self, z: torch.Tensor, tau: float) -> torch.Tensor:
        # Moreau: prox_{tau f}(z) = z - proj_{tau * weight * dual ball}(z).
        return z - self._project(z, tau * self.weight)


class LinfVTV(_DualBallNorm):
    """L-inf vectorial TV: weight * sum_{pixel, direction} max_bins |z| (paper D eq. 4)."""

    name = "linf_vtv"

    def _project(self, z: torch.Tensor, radius: float) -> torch.Tensor:
        return project_l1_ball(z, radius, dim=0)

    def norm_value(self, z: torch.Tensor) -> float:
        return float(z.abs().amax(0).sum())


class TNV(_DualBallNorm):
    """Total nuclear variation: weight * sum_pixels ||J||_* (paper D eq. 3)."""

    name = "tnv"

    def _project(self, z: torch.Tensor, radius: float) -> torch.Tensor:
        return project_spectral_ball(z, radius)

    def norm_value(self, z: torch.Tensor) -> float:
        return float(nuclear_norms(z).sum())


class ChannelTV(_DualBallNorm):
    """Channel-wise isotropic TV: weight * sum_{bins, pixels} ||grad u_i||_2 (paper D eq. 2)."""

    name = "tv"

    def _project(self, z: torch.Tensor, radius: float) -> torch.Tensor:
        magnitude = torch.sqrt((z * z).sum(1, keepdim=True))
        return z * torch.clamp(radius / magnitude.clamp_min(1e-30), max=1.0)

    def norm_value(self, z: torch.Tensor) -> float:
        return float(torch.sqrt((z * z).sum(1)).sum())


REGULARIZERS: dict[str, type[_DualBallNorm]] = {"linf_vtv": LinfVTV, "tnv": TNV, "tv": ChannelTV}
