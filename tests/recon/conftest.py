"""Fixtures for the reconstruction tests: a tiny dense-matrix operator."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from algorithms.operators.base import LinearOperator


class DenseOperator(LinearOperator):
    """y = M x for a small dense matrix M, with arbitrary domain/range shapes (tests only)."""

    def __init__(
        self, matrix: np.ndarray, domain_shape: tuple[int, ...], range_shape: tuple[int, ...]
    ):
        self.matrix = torch.as_tensor(matrix, dtype=torch.float32)
        self.domain_shape, self.range_shape = tuple(domain_shape), tuple(range_shape)
        assert self.matrix.shape == (int(np.prod(range_shape)), int(np.prod(domain_shape)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch = x.shape[: x.ndim - len(self.domain_shape)]
        flat = x.reshape(*batch, -1)
        return (flat @ self.matrix.T).reshape(*batch, *self.range_shape)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        batch = y.shape[: y.ndim - len(self.range_shape)]
        flat = y.reshape(*batch, -1)
        return (flat @ self.matrix).reshape(*batch, *self.domain_shape)


@pytest.fixture
def dense_operator():
    """The DenseOperator class (construct with a matrix and shapes)."""
    return DenseOperator
