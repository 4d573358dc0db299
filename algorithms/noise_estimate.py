"""Blind estimate of the relative Gaussian noise level of projection data (no clean data needed)."""

from __future__ import annotations

import numpy as np

# 1 / Phi^-1(3/4): the median absolute value of a zero-mean Gaussian is 0.6745 sigma
_MAD_TO_SIGMA = 1.4826


def noise_sigma(data: np.ndarray) -> float:
    """Standard deviation of additive white noise in ``data`` (..., rows, cols).

    The mixed second difference (a - b - c + d) / 2 over every 2 x 2 block has the noise's
    variance for white noise and is near zero on smooth projections; its median absolute value
    ignores the few blocks on silhouettes and edges (Donoho's MAD idea on a Haar-like filter).
    """
    y = np.asarray(data, dtype=np.float64)
    if y.ndim < 2 or y.shape[-1] < 2 or y.shape[-2] < 2:
        raise ValueError(f"need at least a 2 x 2 image per projection, got shape {y.shape}")
    d = (y[..., :-1, :-1] - y[..., 1:, :-1] - y[..., :-1, 1:] + y[..., 1:, 1:]) / 2.0
    return float(_MAD_TO_SIGMA * np.median(np.abs(d)))


def relative_noise_level(data: np.ndarray) -> float:
    """Estimated eta = ||e|| / ||p||: the noise sigma over the data's root mean square."""
    y = np.asarray(data, dtype=np.float64)
    rms = float(np.sqrt(np.mean(y**2)))
    return noise_sigma(y) / rms if rms > 0 else 0.0
