"""Spectral regularisers: the l1-ball and spectral-norm projections against brute force, values, L-curve corner."""

import numpy as np
import pytest
import torch

from algorithms.spectral.joint import lcurve_corner
from algorithms.spectral.regularizers import (
    TNV,
    ChannelTV,
    LinfVTV,
    project_l1_ball,
    project_spectral_ball,
)


def _duchi_reference(v: np.ndarray, radius: float) -> np.ndarray:
    """Sort-based projection onto the l1 ball (Duchi et al. 2008), one vector."""
    if np.abs(v).sum() <= radius:
        return v.copy()
    u = np.sort(np.abs(v))[::-1]
    css = np.cumsum(u)
    k = np.arange(1, v.size + 1)
    rho = np.nonzero(u - (css - radius) / k > 0)[0][-1]
    theta = (css[rho] - radius) / (rho + 1)
    return np.sign(v) * np.maximum(np.abs(v) - theta, 0.0)


def test_l1_ball_projection_matches_sort_based_reference(rng):
    v = rng.normal(size=(15, 2, 6, 5)) * rng.uniform(0.1, 2.0, size=(1, 2, 6, 5))
    radius = 1.5
    got = project_l1_ball(torch.tensor(v, dtype=torch.float64), radius, dim=0).numpy()
    for idx in np.ndindex(v.shape[1:]):
        ref = _duchi_reference(v[(slice(None), *idx)], radius)
        np.testing.assert_allclose(got[(slice(None), *idx)], ref, atol=1e-10)
    assert np.all(np.abs(got).sum(0) <= radius + 1e-9)


def test_l1_ball_projection_is_the_nearest_feasible_point(rng):
    v = rng.normal(size=(7,)) * 3
    p = project_l1_ball(torch.tensor(v[:, None], dtype=torch.float64), 1.0).numpy()[:, 0]
    # variational inequality <v - p, q - p> <= 0 for feasible q (random points of the ball)
    for _ in range(200):
        q = rng.normal(size=7)
        q *= rng.uniform(0, 1) / np.abs(q).sum()
        assert np.dot(v - p, q - p) <= 1e-9
        assert np.linalg.norm(v - p) <= np.linalg.norm(v - q) + 1e-12


def test_spectral_ball_projection_matches_svd(rng):
    bins = 9
    jac = rng.normal(size=(bins, 2, 4, 4))
    jac[:, :, 0, 0] = 0.0  # a zero Jacobian stays zero
    jac[:, 1, 1, 1] = 2.0 * jac[:, 0, 1, 1]  # a rank-1 Jacobian
    radius = 0.8
    got = project_spectral_ball(torch.tensor(jac), radius).numpy()
    for i, j in np.ndindex(4, 4):
        m = jac[:, :, i, j].T  # 2 x bins
        u, s, vt = np.linalg.svd(m, full_matrices=False)
        ref = (u * np.minimum(s, radius)) @ vt
        np.testing.assert_allclose(got[:, :, i, j].T, ref, atol=1e-9)


def test_values_match_their_definitions(rng):
    z = rng.normal(size=(5, 2, 3, 4))
    t = torch.tensor(z)
    assert LinfVTV(2.0).value(t) == pytest.approx(2.0 * np.abs(z).max(0).sum())
    nuclear = sum(
        np.linalg.svd(z[:, :, i, j].T, compute_uv=False).sum() for i, j in np.ndindex(3, 4)
    )
    assert TNV(1.0).value(t) == pytest.approx(nuclear)
    assert ChannelTV(1.0).value(t) == pytest.approx(np.sqrt((z**2).sum(1)).sum())


@pytest.mark.parametrize("cls", [LinfVTV, TNV, ChannelTV])
def test_prox_and_conjugate_satisfy_moreau(cls, rng):
    f = cls(0.7)
    z = torch.tensor(rng.normal(size=(4, 2, 3, 3)))
    tau = 0.3
    # Moreau: z = prox_{tau f}(z) + tau prox_{f*/tau}(z / tau); f* is a ball indicator
    recomposed = f.prox(z, tau) + tau * f.prox_conjugate(z / tau, 1.0 / tau)
    np.testing.assert_allclose(recomposed.numpy(), z.numpy(), atol=1e-10)
    # prox decreases f + distance: compare with the unmoved point
    p = f.prox(z, tau)
    assert f.value(p) + float(((p - z) ** 2).sum()) / (2 * tau) <= f.value(z) + 1e-12


def test_regulariser_rejects_non_positive_weight():
    with pytest.raises(ValueError, match="positive"):
        LinfVTV(0.0)


def test_lcurve_corner_finds_the_elbow():
    residual = [1.0, 1.1, 1.3, 2.0, 4.0, 8.0]
    regulariser = [10.0, 5.0, 2.0, 1.6, 1.4, 1.3]
    assert lcurve_corner(residual, regulariser) == 2
    with pytest.raises(ValueError):
        lcurve_corner([1.0, 2.0], [2.0, 1.0])


def test_fused_kernels_projections_match_the_references(rng):
    """The numba kernels' per-pixel projections (float32) against Duchi and the SVD."""
    from algorithms.spectral import fastpdhg

    radius = 0.7
    for _ in range(50):
        v = (rng.normal(size=15) * rng.uniform(0.05, 1.0)).astype(np.float32)
        got = v.copy()
        fastpdhg._project_l1(got, radius)
        np.testing.assert_allclose(got, _duchi_reference(v.astype(np.float64), radius), atol=1e-5)
        jac = rng.normal(size=(2, 15)).astype(np.float32)
        gy, gx = jac[0].copy(), jac[1].copy()
        fastpdhg._project_spectral(gy, gx, radius)
        u, s, vt = np.linalg.svd(jac.astype(np.float64), full_matrices=False)
        ref = (u * np.minimum(s, radius)) @ vt
        np.testing.assert_allclose(np.stack([gy, gx]), ref, atol=1e-5)
