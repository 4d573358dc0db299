"""The linear-operator interface every projector and regulariser operator implements."""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``"cpu"`` by default; ``"cuda"`` only when asked and available (clear error otherwise)."""
    dev = torch.device(device or "cpu")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' was requested but no CUDA device is available")
    return dev


class LinearOperator(ABC):
    """A linear map A: R^domain_shape -> R^range_shape in float32 torch tensors.

    ``forward`` and ``adjoint`` accept optional leading batch axes: x of shape
    (*batch, *domain_shape) maps to (*batch, *range_shape). ``adjoint`` is the exact
    transpose of ``forward`` (checked by tests/test_operator_registry.py for every operator).
    """

    domain_shape: tuple[int, ...]
    range_shape: tuple[int, ...]
    device: torch.device = torch.device("cpu")

    @abstractmethod
    def forward(self, x: torch.Tensor) -> torch.Tensor: ...

    @abstractmethod
    def adjoint(self, y: torch.Tensor) -> torch.Tensor: ...

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward(x)

    @property
    def T(self) -> LinearOperator:  # noqa: N802 - the usual name for a transpose
        return AdjointOperator(self)

    _norm_cache: float | None = None

    def norm(self, iterations: int = 50, seed: int = 0) -> float:
        """Operator 2-norm ||A|| by power iteration on A^T A (cached)."""
        if self._norm_cache is None:
            self._norm_cache = power_norm(self, iterations=iterations, seed=seed)
        return self._norm_cache


class AdjointOperator(LinearOperator):
    """A^T as an operator in its own right."""

    def __init__(self, op: LinearOperator) -> None:
        self.op = op
        self.domain_shape = op.range_shape
        self.range_shape = op.domain_shape
        self.device = op.device

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.op.adjoint(x)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        return self.op.forward(y)


def power_norm(op: LinearOperator, iterations: int = 50, seed: int = 0) -> float:
    """Largest singular value of ``op`` by power iteration on A^T A."""
    gen = torch.Generator(device="cpu").manual_seed(seed)
    x = torch.rand(op.domain_shape, generator=gen, dtype=torch.float32).to(op.device)
    x /= torch.linalg.vector_norm(x)
    sigma = 0.0
    for _ in range(iterations):
        y = op.adjoint(op.forward(x))
        n = float(torch.linalg.vector_norm(y))
        if n == 0.0:
            return 0.0
        sigma = n
        x = y / n
    return float(sigma**0.5)
