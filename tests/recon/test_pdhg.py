"""PDHG engine, convex functions and the gradient operator on tiny problems with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import nnls
from skimage.restoration import denoise_tv_chambolle

from algorithms.operators.base import LinearOperator
from algorithms.operators.gradient import Gradient2D, Gradient3D
from algorithms.recon import (
    BlockFunction,
    BlockOperator,
    L1Norm,
    L2Data,
    L21Norm,
    NonNegative,
    ScaledFunction,
    ZeroFunction,
    pdhg,
    tv,
)


class _Identity(LinearOperator):
    def __init__(self, shape: tuple[int, ...]) -> None:
        self.domain_shape = self.range_shape = shape

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.clone()

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        return y.clone()


@pytest.mark.parametrize("cls,shape", [(Gradient2D, (5, 7)), (Gradient3D, (3, 4, 6))])
def test_gradient_adjoint_and_neumann(cls, shape, rng):
    op = cls(shape)
    x = torch.tensor(rng.standard_normal((2, *shape)), dtype=torch.float32)  # batched
    y = torch.tensor(rng.standard_normal((2, len(shape), *shape)), dtype=torch.float32)
    gx = op.forward(x)
    assert gx.shape == (2, len(shape), *shape)
    lhs, rhs = float(torch.sum(gx * y)), float(torch.sum(x * op.adjoint(y)))
    assert abs(lhs - rhs) <= 1e-4 * max(abs(lhs), 1.0)
    # forward difference with a zero last slot along each axis
    assert torch.allclose(gx[0, -1].narrow(-1, shape[-1] - 1, 1), torch.zeros(1))
    ramp = torch.arange(shape[-1], dtype=torch.float32).expand(*shape)
    d = op.forward(ramp)
    assert torch.allclose(d[-1][..., :-1], torch.ones(1))
    assert float(d[:-1].abs().max()) == 0.0
    assert op.norm() <= (4 * len(shape)) ** 0.5 + 1e-3


def test_pdhg_nonnegative_least_squares_matches_nnls(dense_operator, rng):
    m = rng.standard_normal((30, 16))
    b = m @ rng.standard_normal(16)  # a signed truth, so x >= 0 binds
    op = dense_operator(m, (4, 4), (30,))
    res = pdhg(op, L2Data(torch.tensor(b, dtype=torch.float32)), NonNegative(), iterations=4000)
    x_ref, r_norm = nnls(m, b)
    assert np.abs(res.image.numpy().ravel() - x_ref).max() < 2e-3 * max(1.0, np.abs(x_ref).max())
    assert (x_ref == 0).any(), "the constraint should be active somewhere to make the test bite"
    objective = [r["objective"] for r in res.convergence]
    optimum = 0.5 * r_norm**2
    assert abs(objective[-1] - optimum) < 1e-4 * optimum < objective[0] - optimum
    gaps = [objective[k] - optimum for k in (0, 2, 20, len(objective) - 1)]
    assert all(a > b for a, b in zip(gaps, gaps[1:], strict=False)), gaps  # PDHG is not monotone
    assert len(res.convergence) < 4000, "should stop on the residuals well before the cap"
    first, last = res.convergence[1], res.convergence[-1]
    assert last["primal_residual"] < 1e-3 * first["primal_residual"]
    assert last["dual_residual"] < 1e-3 * first["dual_residual"]


def test_tv_identity_matches_scikit_image_chambolle(rng):
    img = np.zeros((24, 24))
    img[6:18, 8:20] = 1.0
    img[10:14, 4:10] = 0.5
    noisy = img + 0.2 * rng.standard_normal(img.shape) + 1.0  # positive, so x >= 0 is inactive
    lam = 0.15
    res = tv(_Identity((24, 24)), torch.tensor(noisy, dtype=torch.float32), lam, iterations=2000)
    ref = denoise_tv_chambolle(noisy, weight=lam, eps=1e-8, max_num_iter=20000)
    assert np.abs(res.image.numpy() - ref).max() < 2e-3
    # and the weight matters: a different weight is far away
    other = denoise_tv_chambolle(noisy, weight=2 * lam, eps=1e-8, max_num_iter=5000)
    assert np.abs(res.image.numpy() - other).max() > 0.05
    assert res.convergence[-1]["residual"] < 1e-4


def test_tv_nonnegativity_is_enforced(rng):
    noisy = torch.tensor(0.3 * rng.standard_normal((16, 16)) - 0.2, dtype=torch.float32)
    res = tv(_Identity((16, 16)), noisy, 0.05, iterations=200)
    assert float(res.image.min()) >= 0.0
    free = tv(_Identity((16, 16)), noisy, 0.05, iterations=200, nonneg=False)
    assert float(free.image.min()) < -0.05


def test_pdhg_block_operator_l1_denoise_and_callback_stop(rng):
    # min ||x - b||_1 + 0 with K = [I]: the answer is b itself
    b = torch.tensor(rng.standard_normal((8, 8)), dtype=torch.float32)
    K = BlockOperator([_Identity((8, 8))])  # noqa: N806
    f = BlockFunction([L1Norm(weight=1.0, b=b)])
    res = pdhg(K, f, ZeroFunction(), iterations=500)
    assert float((res.image - b).abs().max()) < 1e-3

    seen: list[int] = []

    def stop_at_three(state):
        seen.append(state.iteration)
        assert state.estimate is not None and state.estimate().shape == (8, 8)
        return state.iteration == 3

    stopped = pdhg(K, f, ZeroFunction(), iterations=50, tol=0, callback=stop_at_three)
    assert seen == [1, 2, 3] and stopped.stopped_early and len(stopped.convergence) == 3
    assert set(stopped.convergence[0]) >= {"iteration", "objective", "residual"}


def test_function_conjugate_proxes_satisfy_moreau(rng):
    y = torch.tensor(rng.standard_normal((2, 5, 5)), dtype=torch.float32)
    b = torch.tensor(rng.standard_normal((2, 5, 5)), dtype=torch.float32)
    sigma = 0.7
    for fn in (L2Data(b, weight=2.0), L21Norm(0.8), L1Norm(0.5, b=b), NonNegative()):
        closed = fn.prox_conjugate(y, sigma)
        moreau = y - sigma * fn.prox(y / sigma, 1.0 / sigma)
        assert torch.allclose(closed, moreau, atol=1e-5), type(fn).__name__
    scaled = ScaledFunction(L21Norm(1.0), 0.8)
    assert torch.allclose(scaled.prox_conjugate(y, sigma), L21Norm(0.8).prox_conjugate(y, sigma))
    assert torch.allclose(scaled.prox(y, sigma), L21Norm(0.8).prox(y, sigma), atol=1e-6)


def test_pdhg_rejects_mismatched_blocks():
    K = BlockOperator([_Identity((4,)), _Identity((4,))])  # noqa: N806
    with pytest.raises(ValueError, match="blocks"):
        pdhg(K, BlockFunction([ZeroFunction()]), ZeroFunction())
    with pytest.raises(TypeError):
        pdhg(K, ZeroFunction(), ZeroFunction())


def test_pdhg_adaptive_and_per_block_steps_reach_the_same_minimiser(dense_operator, rng):
    m = rng.standard_normal((30, 16))
    b = torch.tensor(m @ rng.standard_normal(16), dtype=torch.float32)
    op = dense_operator(m, (16,), (30,))
    x_ref, _ = nnls(m, b.numpy().astype(np.float64))
    # badly scaled fixed steps (tau / sigma = 1e6) are slow; residual balancing repairs them
    L = op.norm()  # noqa: N806
    slow = pdhg(op, L2Data(b), NonNegative(), tau=1e3 / L, sigma=1e-3 / L, iterations=100, tol=0)
    fast = pdhg(
        op,
        L2Data(b),
        NonNegative(),
        tau=100 / L,
        sigma=0.01 / L,
        iterations=300,
        tol=0,
        adaptive=True,
    )
    err = {
        k: float(np.abs(r.image.numpy() - x_ref).max()) for k, r in (("slow", slow), ("fast", fast))
    }
    assert err["fast"] < 1e-5 < err["slow"], err
    # one dual step per block: [A; I] with f = [L2, 0-weight L1] is the same NNLS problem
    K = BlockOperator([op, dense_operator(np.eye(16), (16,), (16,))])  # noqa: N806
    f = BlockFunction([L2Data(b), L1Norm(weight=0.0)])
    res = pdhg(
        K,
        f,
        NonNegative(),
        tau=0.5 / K.norm(),
        sigma=(1.0 / K.norm(), 2.0 / K.norm()),
        iterations=3000,
    )
    assert float(np.abs(res.image.numpy() - x_ref).max()) < 1e-2


def test_tv_converges_the_same_in_any_length_unit() -> None:
    """The same scan written with 0.1 or 20 units per voxel: identical physical iterates when
    length_scale is the voxel size (it was 7 dB worse after 100 iterations at 0.1 without)."""
    from dataclasses import replace

    from algorithms.geometry import VolumeGrid
    from algorithms.operators.projector import make_projector
    from algorithms.recon.tv import tv
    from algorithms.simulate import SimulationRequest, default_geometry, simulate

    geo = default_geometry("parallel2d", size=32, angles=24)
    sim = simulate("two_materials", SimulationRequest(geometry=geo, noise=0.01, seed=1))
    y = torch.as_tensor(sim.data, dtype=torch.float32)
    images = []
    for v in (1.0, 0.1, 20.0):
        scaled = replace(
            geo,
            det_spacing=geo.det_spacing * v,
            volume=VolumeGrid(shape=(32, 32), voxel_size=(v, v)),
        )
        op = make_projector(scaled)
        lam = 0.05 * v  # the same physical weight: lam scales with A (the auto rule does this)
        result = tv(op, y, lam, iterations=60, tol=0.0, length_scale=v)
        images.append(result.image.numpy() * v)  # attenuation per pixel
    scale = float(np.abs(images[0]).max())
    for other in images[1:]:
        np.testing.assert_allclose(other, images[0], atol=2e-3 * scale)
