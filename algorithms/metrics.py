"""Quality figures: PSNR, SSIM, residual projection error, Dice/IoU, correlation, volume and attenuation error.

Every function takes numpy arrays or torch tensors (moved to the CPU) and returns Python floats.
Where a data range is needed it is taken from the ground truth, never from the estimate, so a
method cannot improve its score by producing outliers.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _as_array(x: Any) -> np.ndarray:
    """numpy float64 view of an array-like or torch tensor (detached, on the CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _same_shape(x: np.ndarray, ref: np.ndarray) -> None:
    if x.shape != ref.shape:
        raise ValueError(f"estimate has shape {x.shape} but the reference has {ref.shape}")


def data_range_of(ref: Any) -> float:
    """max - min of the ground truth (the PSNR/SSIM data range)."""
    r = _as_array(ref)
    return float(r.max() - r.min())


def mse(x: Any, ref: Any) -> float:
    """Mean squared error."""
    a, b = _as_array(x), _as_array(ref)
    _same_shape(a, b)
    return float(np.mean((a - b) ** 2))


def psnr(x: Any, ref: Any, data_range: float | None = None) -> float:
    """Peak signal-to-noise ratio in dB, 10 log10(R^2 / MSE), R = range of the truth by default.

    Infinite for a perfect estimate.
    """
    a, b = _as_array(x), _as_array(ref)
    _same_shape(a, b)
    peak = data_range_of(b) if data_range is None else float(data_range)
    if peak <= 0:
        raise ValueError("the reference is constant: PSNR needs a positive data range")
    err = float(np.mean((a - b) ** 2))
    if err == 0.0:
        return float("inf")
    return float(10.0 * np.log10(peak**2 / err))


def ssim(x: Any, ref: Any, data_range: float | None = None) -> float:
    """Structural similarity (scikit-image, Gaussian-free 7-pixel windows), data range from the truth.

    Works for 2D and 3D arrays; images smaller than 7 pixels along an axis use the largest odd
    window that fits.
    """
    from skimage.metrics import structural_similarity

    a, b = _as_array(x), _as_array(ref)
    _same_shape(a, b)
    peak = data_range_of(b) if data_range is None else float(data_range)
    if peak <= 0:
        raise ValueError("the reference is constant: SSIM needs a positive data range")
    win = min(7, *(n if n % 2 else n - 1 for n in b.shape))
    if win < 3:
        raise ValueError(f"SSIM needs at least 3 pixels along every axis, got {b.shape}")
    return float(structural_similarity(a, b, data_range=peak, win_size=win))


def residual_projection_error(estimate: Any, clean_data: Any, operator: Any = None) -> float:
    """Residual projection error (thesis sec. 4, after Roelandts et al. 2014).

    Mean squared error between the noise-free data p and the estimate's projections p_hat. With
    ``operator`` (a LinearOperator), ``estimate`` is an image and is projected first; without it,
    ``estimate`` already is p_hat.
    """
    if operator is not None:
        import torch

        img = estimate if isinstance(estimate, torch.Tensor) else torch.as_tensor(estimate)
        estimate = operator.forward(img.to(dtype=torch.float32, device=operator.device))
    p_hat, p = _as_array(estimate), _as_array(clean_data)
    if p_hat.size == p.size and p_hat.shape != p.shape:
        p_hat = p_hat.reshape(p.shape)  # (angles, 1, det) against (angles, det)
    return mse(p_hat, p)


def dice(labels: Any, ref: Any, label: int) -> float:
    """Dice coefficient 2|A n B| / (|A| + |B|) of one label; 1.0 when the label is absent from both."""
    a, b = np.asarray(labels) == label, np.asarray(ref) == label
    _same_shape(a, b)
    total = int(a.sum()) + int(b.sum())
    if total == 0:
        return 1.0
    return float(2.0 * np.logical_and(a, b).sum() / total)


def iou(labels: Any, ref: Any, label: int) -> float:
    """Intersection over union |A n B| / |A u B| of one label; 1.0 when absent from both."""
    a, b = np.asarray(labels) == label, np.asarray(ref) == label
    _same_shape(a, b)
    union = int(np.logical_or(a, b).sum())
    if union == 0:
        return 1.0
    return float(np.logical_and(a, b).sum() / union)


def dice_per_label(labels: Any, ref: Any, include_background: bool = False) -> dict[int, float]:
    """Dice for every label present in the reference (background 0 left out unless asked)."""
    present = sorted(int(v) for v in np.unique(np.asarray(ref)))
    return {lab: dice(labels, ref, lab) for lab in present if include_background or lab != 0}


def iou_per_label(labels: Any, ref: Any, include_background: bool = False) -> dict[int, float]:
    """IoU for every label present in the reference (background 0 left out unless asked)."""
    present = sorted(int(v) for v in np.unique(np.asarray(ref)))
    return {lab: iou(labels, ref, lab) for lab in present if include_background or lab != 0}


def correlation(x: Any, ref: Any) -> float:
    """Pearson correlation coefficient r between estimate and truth (the spectral paper's figure of merit)."""
    a, b = _as_array(x).ravel(), _as_array(ref).ravel()
    _same_shape(a, b)
    da, db = a - a.mean(), b - b.mean()
    denom = float(np.sqrt(np.sum(da**2) * np.sum(db**2)))
    if denom == 0.0:
        raise ValueError("correlation is undefined for a constant image")
    return float(np.sum(da * db) / denom)


def volume_error(
    estimate: Any, reference: Any, label: int | None = None, voxel_volume: float = 1.0
) -> float:
    """Relative volume error (V - V_ref) / V_ref (signed).

    ``estimate`` and ``reference`` are either two volumes (numbers, e.g. of meshes) or two label
    maps, in which case ``label`` selects the part (None = everything that is not background) and
    V counts voxels times ``voxel_volume``.
    """
    if np.ndim(estimate) == 0 and np.ndim(reference) == 0:
        v, v_ref = float(estimate), float(reference)
    else:
        a, b = np.asarray(estimate), np.asarray(reference)
        _same_shape(a, b)
        sel_a = a != 0 if label is None else a == label
        sel_b = b != 0 if label is None else b == label
        v, v_ref = float(sel_a.sum()) * voxel_volume, float(sel_b.sum()) * voxel_volume
    if v_ref == 0.0:
        raise ValueError("the reference volume is zero")
    return float((v - v_ref) / v_ref)


def attenuation_error(estimate: Any, reference: Any) -> float:
    """Mean absolute attenuation error over materials, sum |mu_m - mu_m,true| / M (DALM paper, Fig. 9b)."""
    a, b = _as_array(estimate).ravel(), _as_array(reference).ravel()
    _same_shape(a, b)
    if a.size == 0:
        raise ValueError("no attenuations to compare")
    return float(np.mean(np.abs(a - b)))
