"""Convex functions with proximal maps and convex conjugates, the building blocks PDHG combines.

Each ``ConvexFunction`` gives ``value(x)``, ``prox(x, tau)`` = argmin_z f(z) + ||z - x||^2 / (2 tau)
(thesis eq. 3.12) and ``prox_conjugate(y, sigma)``, the prox of the Fenchel conjugate f* (eq. 3.6).
When a function only knows its prox, the conjugate's prox follows from Moreau's identity
prox_{sigma f*}(y) = y - sigma prox_{f / sigma}(y / sigma). New regularisers (graph TV, L-inf VTV,
TNV) subclass ``ConvexFunction`` in their own packages and plug into ``pdhg`` unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

# A primal or dual variable: one tensor, or a tuple of tensors for block (stacked) variables.
Variable = torch.Tensor | tuple[torch.Tensor, ...]


class ConvexFunction:
    """A proper, convex, lower semi-continuous function of a tensor."""

    def value(self, x: torch.Tensor) -> float:
        raise NotImplementedError(f"{type(self).__name__}.value")

    def prox(self, x: torch.Tensor, tau: float) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__}.prox")

    def prox_conjugate(self, y: torch.Tensor, sigma: float) -> torch.Tensor:
        """prox_{sigma f*}(y) by Moreau's identity; subclasses override with a closed form."""
        return y - sigma * self.prox(y / sigma, 1.0 / sigma)

    def conjugate_value(self, y: torch.Tensor) -> float:
        """f*(y) = sup_x <y, x> - f(x) (used for duality gaps; +inf outside the domain)."""
        raise NotImplementedError(f"{type(self).__name__}.conjugate_value")


class ZeroFunction(ConvexFunction):
    """f = 0 (an unconstrained primal)."""

    def value(self, x: torch.Tensor) -> float:
        return 0.0

    def prox(self, x: torch.Tensor, tau: float) -> torch.Tensor:
        return x

    def prox_conjugate(self, y: torch.Tensor, sigma: float) -> torch.Tensor:
        return torch.zeros_like(y)  # f* is the indicator of {0}


class NonNegative(ConvexFunction):
    """Indicator of x >= 0 (the usual attenuation constraint)."""

    def value(self, x: torch.Tensor) -> float:
        return 0.0 if bool((x >= 0).all()) else math.inf

    def prox(self, x: torch.Tensor, tau: float) -> torch.Tensor:
        return torch.clamp(x, min=0.0)

    def prox_conjugate(self, y: torch.Tensor, sigma: float) -> torch.Tensor:
        return torch.clamp(y, max=0.0)  # f* is the indicator of y <= 0

    def conjugate_value(self, y: torch.Tensor) -> float:
        return 0.0 if bool((y <= 0).all()) else math.inf


class IndicatorBox(ConvexFunction):
    """Indicator of lower <= x <= upper (either bound may be None)."""

    def __init__(self, lower: float | None = None, upper: float | None = None) -> None:
        if lower is not None and upper is not None and lower > upper:
            raise ValueError(f"IndicatorBox lower {lower} exceeds upper {upper}")
        self.lower, self.upper = lower, upper

    def value(self, x: torch.Tensor) -> float:
        ok = True
        if self.lower is not None:
            ok = ok and bool((x >= self.lower).all())
        if self.upper is not None:
            ok = ok and bool((x <= self.upper).all())
        return 0.0 if ok else math.inf

    def prox(self, x: torch.Tensor, tau: float) -> torch.Tensor:
        return torch.clamp(x, min=self.lower, max=self.upper)


class L2Data(ConvexFunction):
    """f(z) = weight / 2 * ||z - b||^2, the Gaussian data term (b: the measured data)."""

    def __init__(self, b: torch.Tensor, weight: float = 1.0) -> None:
        if weight <= 0:
            raise ValueError(f"L2Data weight must be positive, got {weight}")
        self.b, self.weight = b, float(weight)

    def value(self, x: torch.Tensor) -> float:
        return 0.5 * self.weight * float(torch.sum((x - self.b) ** 2))

    def prox(self, x: torch.Tensor, tau: float) -> torch.Tensor:
        tw = tau * self.weight
        return (x + tw * self.b) / (1.0 + tw)

    def prox_conjugate(self, y: torch.Tensor, sigma: float) -> torch.Tensor:
        # f*(q) = <q, b> + ||q||^2 / (2 weight)
        return (y - sigma * self.b) / (1.0 + sigma / self.weight)

    def conjugate_value(self, y: torch.Tensor) -> float:
        return float(torch.sum(y * self.b)) + float(torch.sum(y * y)) / (2.0 * self.weight)


class L1Norm(ConvexFunction):
    """f(z) = weight * ||z - b||_1 (b optional): robust data term or anisotropic sparsity."""

    def __init__(self, weight: float = 1.0, b: torch.Tensor | None = None) -> None:
        self.weight, self.b = float(weight), b

    def _shift(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.b is None else x - self.b

    def value(self, x: torch.Tensor) -> float:
        return self.weight * float(torch.sum(torch.abs(self._shift(x))))

    def prox(self, x: torch.Tensor, tau: float) -> torch.Tensor:
        z = self._shift(x)
        shrunk = torch.sign(z) * torch.clamp(torch.abs(z) - tau * self.weight, min=0.0)
        return shrunk if self.b is None else shrunk + self.b

    def prox_conjugate(self, y: torch.Tensor, sigma: float) -> torch.Tensor:
        # f*(q) = <q, b> + indicator(|q| <= weight): shift, then clip to the box
        z = y if self.b is None else y - sigma * self.b
        return torch.clamp(z, -self.weight, self.weight)

    def conjugate_value(self, y: torch.Tensor) -> float:
        if bool((torch.abs(y) > self.weight * (1 + 1e-6)).any()):
            return math.inf
        return 0.0 if self.b is None else float(torch.sum(y * self.b))


class L21Norm(ConvexFunction):
    """f(p) = weight * sum_pixels ||p[:, pixel]||_2 over the component ``axis`` (isotropic TV of D x).

    With p = D x from ``Gradient2D``/``Gradient3D`` (components on axis 0), f(D x) is the isotropic
    total variation. The conjugate is the indicator of the ball ||q[:, pixel]||_2 <= weight, so its
    prox is a pixelwise projection.
    """

    def __init__(self, weight: float = 1.0, axis: int = 0) -> None:
        if weight < 0:
            raise ValueError(f"L21Norm weight must be >= 0, got {weight}")
        self.weight, self.axis = float(weight), int(axis)

    def _magnitude(self, p: torch.Tensor) -> torch.Tensor:
        # a sum of squared components: torch's vector_norm over a leading axis is ~30x slower
        components = p.unbind(self.axis)
        sq = components[0] * components[0]
        for c in components[1:]:
            sq = sq + c * c
        return torch.sqrt(sq).unsqueeze(self.axis)

    def value(self, x: torch.Tensor) -> float:
        return self.weight * float(torch.sum(self._magnitude(x)))

    def prox(self, x: torch.Tensor, tau: float) -> torch.Tensor:
        mag = self._magnitude(x)
        scale = torch.clamp(1.0 - tau * self.weight / torch.clamp(mag, min=1e-30), min=0.0)
        return x * scale

    def prox_conjugate(self, y: torch.Tensor, sigma: float) -> torch.Tensor:
        if self.weight == 0.0:
            return torch.zeros_like(y)
        mag = self._magnitude(y)
        return y / torch.clamp(mag / self.weight, min=1.0)

    def conjugate_value(self, y: torch.Tensor) -> float:
        over = bool((self._magnitude(y) > self.weight * (1 + 1e-6)).any())
        return math.inf if over else 0.0


class ScaledFunction(ConvexFunction):
    """g(x) = scale * f(x) for scale > 0 (prox_{tau g} = prox_{tau scale f})."""

    def __init__(self, function: ConvexFunction, scale: float) -> None:
        if scale <= 0:
            raise ValueError(f"scale must be positive, got {scale}")
        self.function, self.scale = function, float(scale)

    def value(self, x: torch.Tensor) -> float:
        return self.scale * self.function.value(x)

    def prox(self, x: torch.Tensor, tau: float) -> torch.Tensor:
        return self.function.prox(x, tau * self.scale)

    def prox_conjugate(self, y: torch.Tensor, sigma: float) -> torch.Tensor:
        # (s f)*(q) = s f*(q / s)  =>  prox_{sigma (s f)*}(y) = s prox_{(sigma / s) f*}(y / s)
        return self.scale * self.function.prox_conjugate(y / self.scale, sigma / self.scale)

    def conjugate_value(self, y: torch.Tensor) -> float:
        return self.scale * self.function.conjugate_value(y / self.scale)


class BlockFunction:
    """f(y_1, ..., y_m) = sum_i f_i(y_i), separable over the blocks of a ``BlockOperator`` range.

    ``sigma`` may be one step for all blocks or one per block.
    """

    def __init__(self, functions: Sequence[ConvexFunction]) -> None:
        if len(functions) == 0:
            raise ValueError("BlockFunction needs at least one function")
        self.functions = tuple(functions)

    def __len__(self) -> int:
        return len(self.functions)

    def _steps(self, step: float | Sequence[float]) -> tuple[float, ...]:
        if isinstance(step, int | float):
            return (float(step),) * len(self.functions)
        steps = tuple(float(s) for s in step)
        if len(steps) != len(self.functions):
            raise ValueError(f"{len(steps)} step sizes for {len(self.functions)} blocks")
        return steps

    def _blocks(self, y: Variable) -> tuple[torch.Tensor, ...]:
        if not isinstance(y, tuple) or len(y) != len(self.functions):
            got = len(y) if isinstance(y, tuple) else "a single tensor"
            raise ValueError(f"BlockFunction of {len(self.functions)} blocks got {got}")
        return y

    def value(self, y: Variable) -> float:
        return sum(f.value(b) for f, b in zip(self.functions, self._blocks(y), strict=True))

    def prox(self, y: Variable, tau: float | Sequence[float]) -> tuple[torch.Tensor, ...]:
        steps = self._steps(tau)
        return tuple(
            f.prox(b, s) for f, b, s in zip(self.functions, self._blocks(y), steps, strict=True)
        )

    def prox_conjugate(
        self, y: Variable, sigma: float | Sequence[float]
    ) -> tuple[torch.Tensor, ...]:
        steps = self._steps(sigma)
        return tuple(
            f.prox_conjugate(b, s)
            for f, b, s in zip(self.functions, self._blocks(y), steps, strict=True)
        )

    def conjugate_value(self, y: Variable) -> float:
        return sum(
            f.conjugate_value(b) for f, b in zip(self.functions, self._blocks(y), strict=True)
        )
