"""Adjointness and power-iteration stability of every registered linear operator."""

from __future__ import annotations

import pytest
import torch

from algorithms.operators.base import power_norm
from algorithms.operators.registry import registered_operators

OPERATORS = registered_operators()


@pytest.mark.parametrize("name,factory", OPERATORS, ids=[name for name, _ in OPERATORS])
def test_registered_operator_is_adjoint(name: str, factory) -> None:
    op = factory()
    gen = torch.Generator().manual_seed(7)
    for _ in range(2):
        x = torch.randn(op.domain_shape, generator=gen).to(op.device)
        y = torch.randn(op.range_shape, generator=gen).to(op.device)
        ax = op.forward(x)
        aty = op.adjoint(y)
        assert tuple(ax.shape) == tuple(op.range_shape)
        assert tuple(aty.shape) == tuple(op.domain_shape)
        lhs = float(torch.sum(ax.double() * y.double()))
        rhs = float(torch.sum(x.double() * aty.double()))
        scale = float(torch.linalg.vector_norm(ax)) * float(torch.linalg.vector_norm(y))
        assert abs(lhs - rhs) <= 1e-4 * max(abs(lhs), 1e-3 * scale), (name, lhs, rhs)


@pytest.mark.parametrize("name,factory", OPERATORS, ids=[name for name, _ in OPERATORS])
def test_registered_operator_batches(name: str, factory) -> None:
    op = factory()
    gen = torch.Generator().manual_seed(3)
    x = torch.rand((2, *op.domain_shape), generator=gen).to(op.device)
    y = torch.rand((2, *op.range_shape), generator=gen).to(op.device)
    fx, ay = op.forward(x), op.adjoint(y)
    for k in range(2):
        torch.testing.assert_close(fx[k], op.forward(x[k]), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(ay[k], op.adjoint(y[k]), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name,factory", OPERATORS, ids=[name for name, _ in OPERATORS])
def test_registered_operator_norm_is_stable(name: str, factory) -> None:
    op = factory()
    first = power_norm(op, iterations=60, seed=0)
    second = power_norm(op, iterations=60, seed=1)
    assert first > 0
    assert abs(first - second) <= 0.01 * max(first, second), (name, first, second)
    # the norm bounds every image: ||A x|| <= ||A|| ||x||
    x = torch.randn(op.domain_shape, generator=torch.Generator().manual_seed(5)).to(op.device)
    ratio = float(torch.linalg.vector_norm(op.forward(x)) / torch.linalg.vector_norm(x))
    assert ratio <= first * 1.01
