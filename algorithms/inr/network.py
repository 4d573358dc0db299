"""The SIREN coordinate network f_Θ(x) (paper C eq. 1, thesis eq. 4.1) and its configuration."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn


@dataclass(frozen=True, kw_only=True)
class SirenConfig:
    """Architecture of the network: ``depth`` hidden width×width sine layers after the input layer.

    Defaults are paper C §3.1: 3 hidden layers of 128, ω = 30. With ``output_bias=False`` the
    parameter counts equal the paper's Table 2 (50,048 for width 128 in 2D).
    """

    in_features: int = 2
    width: int = 128
    depth: int = 3
    omega: float = 30.0
    output_bias: bool = False

    def __post_init__(self) -> None:
        if self.in_features not in (2, 3):
            raise ValueError(f"in_features must be 2 or 3, got {self.in_features}")
        if self.width < 1 or self.depth < 0:
            raise ValueError(f"width must be >= 1 and depth >= 0, got {self.width}, {self.depth}")
        if not math.isfinite(self.omega) or self.omega <= 0:
            raise ValueError(f"omega must be positive, got {self.omega}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> SirenConfig:
        return cls(**values)


class SineLayer(nn.Module):
    """h(z) = sin(ω (W z + b)) with the SIREN initialisation of W (Sitzmann et al. 2020)."""

    def __init__(self, n_in: int, n_out: int, omega: float, first: bool) -> None:
        super().__init__()
        self.omega = float(omega)
        self.linear = nn.Linear(n_in, n_out)
        # First layer U(-1/n, 1/n); hidden layers U(±sqrt(6/n)/ω) keep activations arcsine-distributed.
        bound = 1.0 / n_in if first else math.sqrt(6.0 / n_in) / self.omega
        with torch.no_grad():
            self.linear.weight.uniform_(-bound, bound)
            # The bias follows PyTorch's default U(±1/sqrt(n)), as in the SIREN reference code.
            self.linear.bias.uniform_(-1.0 / math.sqrt(n_in), 1.0 / math.sqrt(n_in))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return torch.sin(self.omega * self.linear(z))


class Siren(nn.Module):
    """Coordinates in (-1, 1)^d, shape (..., d), to non-negative values, shape (...)."""

    def __init__(self, config: SirenConfig) -> None:
        super().__init__()
        self.config = config
        layers: list[nn.Module] = [SineLayer(config.in_features, config.width, config.omega, True)]
        for _ in range(config.depth):
            layers.append(SineLayer(config.width, config.width, config.omega, False))
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(config.width, 1, bias=config.output_bias)
        bound = math.sqrt(6.0 / config.width) / config.omega
        with torch.no_grad():
            self.head.weight.uniform_(-bound, bound)
            if self.head.bias is not None:
                self.head.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # ReLU on the output: attenuation is non-negative (paper C §2.1).
        return torch.relu(self.head(self.body(x))).squeeze(-1)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable scalars (paper C Table 2, '# params.')."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
