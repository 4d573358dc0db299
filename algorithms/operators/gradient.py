"""Finite-difference gradients (forward differences, Neumann boundary) as linear operators."""

from __future__ import annotations

import torch

from algorithms.operators.base import LinearOperator, resolve_device


def _forward_difference(x: torch.Tensor, axis: int) -> torch.Tensor:
    """x[i+1] - x[i] along ``axis``, zero in the last slot (Neumann: no flux across the border)."""
    out = torch.zeros_like(x)
    n = x.shape[axis]
    if n > 1:
        out.narrow(axis, 0, n - 1).copy_(x.narrow(axis, 1, n - 1) - x.narrow(axis, 0, n - 1))
    return out


def _forward_difference_adjoint(p: torch.Tensor, axis: int) -> torch.Tensor:
    """Exact transpose of ``_forward_difference`` (minus the backward-difference divergence)."""
    out = torch.zeros_like(p)
    n = p.shape[axis]
    if n == 1:
        return out
    inner = p.narrow(axis, 0, n - 1)  # the last slot of p is never written by the forward map
    out.narrow(axis, 0, n - 1).sub_(inner)
    out.narrow(axis, 1, n - 1).add_(inner)
    return out


class _GradientND(LinearOperator):
    """Gradient of a ``shape`` image: (*batch, *shape) -> (*batch, ndim, *shape).

    Component k is the forward difference along image axis k (for 2D: 0 = rows / -y, 1 = columns / x),
    in units of "per pixel" (the voxel size is not applied, so TV weights are resolution-relative).
    """

    ndim: int

    def __init__(self, shape: tuple[int, ...], device: str | torch.device = "cpu") -> None:
        if len(shape) != self.ndim:
            raise ValueError(f"{type(self).__name__} needs a {self.ndim}D shape, got {shape}")
        self.domain_shape = tuple(int(n) for n in shape)
        self.range_shape = (self.ndim, *self.domain_shape)
        self.device = resolve_device(device)

    def _check(self, t: torch.Tensor, shape: tuple[int, ...], what: str) -> None:
        if tuple(t.shape[t.ndim - len(shape) :]) != shape:
            raise ValueError(f"{what} must end in shape {shape}, got {tuple(t.shape)}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x, self.domain_shape, "gradient input")
        d = self.ndim
        parts = [_forward_difference(x, axis=x.ndim - d + k) for k in range(d)]
        return torch.stack(parts, dim=x.ndim - d)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        self._check(y, self.range_shape, "gradient adjoint input")
        d = self.ndim
        comp_axis = y.ndim - d - 1
        out = torch.zeros(
            y.shape[:comp_axis] + y.shape[comp_axis + 1 :], dtype=y.dtype, device=y.device
        )
        for k in range(d):
            p = y.select(comp_axis, k)
            out += _forward_difference_adjoint(p, axis=p.ndim - d + k)
        return out


class Gradient2D(_GradientND):
    """2D forward-difference gradient, (ny, nx) -> (2, ny, nx); ||D|| <= sqrt(8)."""

    ndim = 2


class Gradient3D(_GradientND):
    """3D forward-difference gradient, (nz, ny, nx) -> (3, nz, ny, nx); ||D|| <= sqrt(12)."""

    ndim = 3


def gradient_for(shape: tuple[int, ...], device: str | torch.device = "cpu") -> _GradientND:
    """The 2D or 3D gradient matching an image shape."""
    if len(shape) == 2:
        return Gradient2D(shape, device=device)
    if len(shape) == 3:
        return Gradient3D(shape, device=device)
    raise ValueError(f"gradient needs a 2D or 3D image shape, got {shape}")
