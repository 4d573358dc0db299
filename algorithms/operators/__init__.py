"""Linear operators with forward/adjoint pairs: projectors, gradients, channel-wise wrappers."""

from algorithms.operators.base import AdjointOperator, LinearOperator, power_norm

__all__ = ["AdjointOperator", "LinearOperator", "power_norm"]
