"""Filtered backprojection: parallel beam, fan beam (flat detector), slice-wise parallel 3D and FDK.

All geometries share one recipe (Kak & Slaney ch. 3; Feldkamp, Davis & Kress 1984 for cone):

    f(x) = sum_theta  dtheta_i * w_redundancy * W_dist(x, theta) * Q_theta(u(x, theta))

- parallel: Q = p * h (ramp filter along the detector), u = x . e_u, W_dist = 1;
- fan / cone, flat detector: the data are rescaled to a virtual detector through the rotation axis
  (u' = u / M, M the magnification), cosine pre-weighted by D / sqrt(D^2 + u'^2 [+ v'^2]) (D the
  source-origin distance), ramp-filtered along u', and backprojected with the distance weight
  1 / U^2, U = (D - x . s) / D, at u' = (x . e_u) / U (and v' = z / U for cone);
- redundancy: the measurements of each line share a weight of one: 1/2 for a full 360-degree
  scan on a centred detector, and on an offset ("half-acquisition") detector Wang's weights,
  1 where the conjugate ray misses the detector and a smooth ramp across the overlap; Parker
  weights for a short fan/cone scan (range < 2 pi, at least pi + the full fan angle); for
  parallel beams over more than pi, per view (1/2 where the opposite direction is also in the
  arc, 1 elsewhere, times the offset-detector weights).

The ramp h is the band-limited Ram-Lak kernel built in the spatial domain (no DC error), applied by
zero-padded FFT and multiplied by an optional window (shepp-logan, cosine, hamming, hann). When a
voxel is wider (or, in 3D, taller) than a detector pixel at the rotation axis, the filtered data
are also averaged over the voxel's footprint (a box: sinc in frequency) so that detail and noise
finer than the grid do not alias into it. The
backprojection is pixel-driven (linear interpolation on the detector; ``_backproject``), independent
of the projector used by the iterative methods. A disk of attenuation 1 reconstructs to 1 (tests/recon/test_fbp.py).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np
import scipy.fft
import torch

from algorithms.geometry import Cone3D, Fan2D, Geometry, Parallel2D, Parallel3D
from algorithms.operators.base import resolve_device
from algorithms.recon._backproject import BackprojectionPlan, backproject

FilterName = Literal["ram-lak", "shepp-logan", "cosine", "hamming", "hann"]
FILTERS: tuple[str, ...] = ("ram-lak", "shepp-logan", "cosine", "hamming", "hann")


def ramp_filter(
    n_det: int, spacing: float, filter: str = "ram-lak", footprint: float = 1.0
) -> torch.Tensor:
    """Frequency response (float64, length n_pad) of the windowed ramp for ``n_det`` bins.

    n_pad is the next power of two >= 2 n_det (so the circular convolution never wraps). The
    response already carries the 1/spacing of the continuous convolution integral.
    ``footprint`` > 1: a voxel spans that many detector bins (at the rotation axis), so the
    filtered data are also averaged over that width (a box, response sinc(f * footprint)) before
    the backprojection samples them at voxel centres: frequencies the voxel grid cannot hold would
    otherwise alias into it as noise and moire.
    """
    if filter not in FILTERS:
        raise ValueError(f"unknown filter {filter!r}; choose one of {', '.join(FILTERS)}")
    n_pad = max(64, 1 << int(math.ceil(math.log2(2 * n_det))))
    n = np.concatenate([np.arange(0, n_pad // 2 + 1), np.arange(-n_pad // 2 + 1, 0)])
    kernel = np.zeros(n_pad)
    kernel[0] = 0.25
    odd = n % 2 == 1
    kernel[odd] = -1.0 / (np.pi * n[odd]) ** 2
    response = np.real(np.fft.fft(kernel))
    omega = 2.0 * np.pi * np.fft.fftfreq(n_pad)  # radians per sample in [-pi, pi)
    if filter == "shepp-logan":
        half = omega / 2.0
        response *= np.where(half == 0, 1.0, np.sin(half) / np.where(half == 0, 1.0, half))
    elif filter == "cosine":
        response *= np.cos(omega / 2.0)
    elif filter == "hamming":
        response *= 0.54 + 0.46 * np.cos(omega)
    elif filter == "hann":
        response *= 0.5 + 0.5 * np.cos(omega)
    if footprint > 1.001:  # (not for round-off around 1: the default grid)
        response *= np.sinc(np.fft.fftfreq(n_pad) * footprint)
    return torch.as_tensor(response / spacing, dtype=torch.float64)


def _filter_rows(
    data: torch.Tensor, spacing: float, filter: str, footprint: float = 1.0
) -> torch.Tensor:
    """Ramp-filter along the last axis (zero-padded, frequency domain)."""
    n_det = data.shape[-1]
    response = ramp_filter(n_det, spacing, filter, footprint)
    n_pad = response.shape[0]
    half = response[: n_pad // 2 + 1]
    if data.device.type == "cpu":  # scipy's pocketfft is far faster than torch's on the CPU here
        spectrum = scipy.fft.rfft(data.numpy(), n=n_pad, axis=-1)
        out = scipy.fft.irfft(spectrum * half.numpy().astype(np.float32), n=n_pad, axis=-1)
        return torch.from_numpy(np.ascontiguousarray(out[..., :n_det], dtype=np.float32))
    spectrum_t = torch.fft.rfft(data, n=n_pad, dim=-1)
    half_t = half.to(device=data.device, dtype=torch.float32)
    return torch.fft.irfft(spectrum_t * half_t, n=n_pad, dim=-1)[..., :n_det]


def angle_weights(angles: np.ndarray) -> np.ndarray:
    """Quadrature weight per angle: half the distance to each neighbour (in sorted order)."""
    n = angles.size
    if n == 1:
        return np.array([np.pi])
    order = np.argsort(angles)
    sorted_angles = angles[order]
    gaps = np.diff(sorted_angles)
    if not np.any(gaps > 0):  # every view at the same angle: share one half turn equally
        return np.full(n, np.pi / n)
    mean_gap = float(np.median(gaps[gaps > 0]))
    left = np.concatenate([[mean_gap], gaps])
    right = np.concatenate([gaps, [mean_gap]])
    weights = np.empty(n)
    weights[order] = 0.5 * (left + right)
    return weights


def _angular_range(angles: np.ndarray) -> float:
    """Covered range: the span plus one angular step (so 180 angles in [0, pi) cover pi)."""
    w = angle_weights(angles)
    return float(np.sum(w))


def parker_weights(
    angles: np.ndarray, gamma: np.ndarray, scan_range: float, max_fan: float
) -> np.ndarray:
    """Parker (1982) short-scan weights, shape (angles, len(gamma)), generalised to overscan.

    ``gamma``: fan angle of each detector column in our frame, where the conjugate of (beta, gamma)
    is (beta + pi - 2 gamma, -gamma); Parker's convention has +2 gamma, so his gamma is -gamma here
    (also mirrored when the angles decrease). ``delta`` = (range - pi) / 2 >= max_fan.
    """
    direction = 1.0 if angles[-1] >= angles[0] else -1.0
    beta = (angles - angles[0]) * direction
    beta = beta - beta.min()
    g = -gamma[None, :] * direction
    b = beta[:, None]
    delta = max((scan_range - np.pi) / 2.0, max_fan)
    w = np.ones((angles.size, gamma.size))
    rise = b < 2.0 * (delta - g)
    w = np.where(rise, np.sin(np.pi / 4.0 * b / np.maximum(delta - g, 1e-12)) ** 2, w)
    fall = b > np.pi - 2.0 * g
    w = np.where(
        fall, np.sin(np.pi / 4.0 * (np.pi + 2.0 * delta - b) / np.maximum(delta + g, 1e-12)) ** 2, w
    )
    return np.clip(w, 0.0, 1.0)


OFFSET_RAMP_PIXELS = 8.0  # narrowest ramp of the offset-detector weight, in detector pixels


def offset_detector_weights(t: np.ndarray, pixel: float) -> np.ndarray:
    """Weight per detector column for scans that see each line from both sides of the axis.

    ``t``: column positions relative to the rotation axis (world units; the virtual detector for
    fan and cone beams), ``pixel`` their spacing. A line through the column at ``t`` is measured
    again at ``-t`` (the conjugate view), except where ``-t`` lies off a detector that is not
    centred on the axis ("half acquisition", an offset detector): there it is measured once.
    The weights satisfy w(t) + w(-t) = 1 where both exist and w = 1 where only ``t`` does
    (Wang, Med. Phys. 29, 2002), rising smoothly (sin^2) over a ramp of at least
    ``OFFSET_RAMP_PIXELS`` pixels, or the whole overlap when the offset is large, so the ramp
    filter sees no step. A detector centred to within a quarter pixel gets 1/2 everywhere.
    """
    near, far = -float(t.min()), float(t.max())  # extent on either side of the axis
    asymmetry = far - near
    if abs(asymmetry) < 0.5 * pixel:
        return np.full(t.shape, 0.5)
    s = t if asymmetry > 0 else -t  # the long side is s > 0
    overlap = max(min(near, far), 0.0)
    ramp = min(overlap, max(abs(asymmetry), OFFSET_RAMP_PIXELS * pixel))
    w = np.where(s > 0, 1.0, 0.0)
    if ramp > 0:
        low = 0.5 * np.sin(0.5 * np.pi * np.clip((s + overlap) / ramp, 0.0, 1.0)) ** 2
        high = 1.0 - 0.5 * np.sin(0.5 * np.pi * np.clip((overlap - s) / ramp, 0.0, 1.0)) ** 2
        w = np.where(s <= 0, low, high)
        w = np.where(s > overlap, 1.0, w)
    return w


def conjugate_counts(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per view, how often the scanned arc holds its direction (``same``, itself included) and the
    opposite one (``opposite``): theta + k pi inside the arc for even and odd k.

    The arc is one interval, from the smallest to the largest angle widened by half a step at
    each end (``angle_weights``' cells), so irregular and unsorted angles count as the range
    they span, not by matching individual views.
    """
    d = angle_weights(angles)
    order = np.argsort(angles)
    lo = float(angles[order[0]] - 0.5 * d[order[0]])
    hi = float(angles[order[-1]] + 0.5 * d[order[-1]])
    eps = 1e-9 * max(1.0, hi - lo)
    turns = int(np.ceil((hi - lo) / np.pi)) + 1
    k = np.arange(-turns, turns + 1)
    shifted = angles[:, None] + k[None, :] * np.pi
    inside = (shifted >= lo - eps) & (shifted < hi - eps)
    same = np.sum(inside & (k[None, :] % 2 == 0), axis=1)
    opposite = np.sum(inside & (k[None, :] % 2 == 1), axis=1)
    return np.maximum(same, 1), opposite


def parallel_redundancy(angles: np.ndarray, t: np.ndarray, pixel: float) -> np.ndarray:
    """Weights (angles, columns) for parallel beams over at least a half turn: every line's
    measurements sum to one, also for arcs between a half and a full turn (each view whose
    opposite direction is in the arc shares its lines with it) and for offset detectors."""
    same, opposite = conjugate_counts(angles)
    across = offset_detector_weights(t, pixel)
    paired = across[None, :] / same[:, None]
    single = 1.0 / same[:, None] * np.ones((1, t.size))
    return np.where(opposite[:, None] > 0, paired, single)


def _centred_on_axis(q: torch.Tensor, geometry: Geometry, t: np.ndarray, pixel: float):  # noqa: ANN202
    """Zero columns added on the short side of an offset detector, so that it is symmetric about
    the axis, with the geometry of the wider detector.

    The ramp filter spreads the weighted data beyond the detector's edge, and the voxels that
    project there need those values: reading zeros instead left a low-frequency bias of 2-5 %
    on half-acquisition scans. A detector centred to within a quarter pixel is returned as is.
    """
    asymmetry = float(t.max() + t.min())  # far side minus near side
    pad = int(math.ceil(abs(asymmetry) / pixel - 1e-6))
    if abs(asymmetry) < 0.5 * pixel or pad == 0:
        return q, geometry
    zeros = torch.zeros((*q.shape[:-1], pad), dtype=q.dtype, device=q.device)
    n_cols = q.shape[-1] + pad
    if asymmetry < 0:  # the detector reaches further on the low-index side: pad the high side
        wide, offset = torch.cat([q, zeros], dim=-1), geometry.center_offset - pad / 2.0
    else:
        wide, offset = torch.cat([zeros, q], dim=-1), geometry.center_offset + pad / 2.0
    wider: Geometry
    if isinstance(geometry, Parallel2D | Fan2D):
        wider = dataclasses.replace(geometry, center_offset=offset, det_count=n_cols)
    else:
        wider = dataclasses.replace(geometry, center_offset=offset, det_cols=n_cols)
    return wide, wider


def _as_tensor(data: np.ndarray | torch.Tensor, shape: tuple[int, ...], device: torch.device):
    t = torch.as_tensor(np.asarray(data) if not isinstance(data, torch.Tensor) else data)
    t = t.to(device=device, dtype=torch.float32)
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"data shape {tuple(t.shape)} does not match the geometry's {shape}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError("data contains NaN or Inf")
    return t


def fbp(
    geometry: Geometry,
    data: np.ndarray | torch.Tensor,
    filter: str = "ram-lak",
    device: str = "cpu",
    circle: bool = False,
) -> torch.Tensor:
    """Filtered backprojection (FDK for ``cone3d``) of ``data`` in the layout of ``geometry``.

    ``data``: sinogram (angles, detector) or projections (angles, rows, cols), line integrals in
    world units. Returns the volume, float32 on ``device``, shape ``geometry.volume.shape``, in
    attenuation per world unit. ``filter``: ram-lak (default), shepp-logan, cosine, hamming, hann.
    ``circle``: zero the voxels outside the in-plane field of view (the largest circle about the
    rotation axis that every view sees; what scikit-image's ``circle=True`` does), where FBP values
    are unreliable. Off by default, like ASTRA.
    """
    dev = resolve_device(device)
    sino = _as_tensor(data, geometry.data_shape, dev)
    angles = geometry.angles_array()
    d_theta = angle_weights(angles)
    scan_range = _angular_range(angles)
    if isinstance(geometry, Parallel2D | Parallel3D):
        volume = _fbp_parallel(geometry, sino, filter, d_theta, scan_range)
    else:
        volume = _fbp_divergent(geometry, sino, filter, d_theta, scan_range)
    if circle:
        volume = volume * field_of_view(geometry).to(volume.device)
    return volume


def field_of_view(geometry: Geometry) -> torch.Tensor:
    """In-plane mask (ny, nx) of the voxels within the radius every view sees (float32 0/1)."""
    if isinstance(geometry, Parallel2D | Fan2D):
        n_cols, spacing = geometry.det_count, geometry.det_spacing
    else:
        n_cols, spacing = geometry.det_cols, geometry.det_spacing[1]
    # outermost detector pixel centres (beyond them the interpolation reads zeros), from the axis
    half = (n_cols - 1) / 2.0 * spacing
    edges = np.array([-half, half]) - geometry.axis_u()
    # over a full turn the long side of an offset detector sees the whole circle it spans
    widest = np.max if _angular_range(geometry.angles_array()) >= 2.0 * math.pi * 0.99 else np.min
    if isinstance(geometry, Fan2D | Cone3D):
        d_so = geometry.source_origin
        virtual = np.abs(edges) / geometry.magnification
        radius = float(widest(d_so * np.sin(np.arctan(virtual / d_so))))
    else:
        radius = float(widest(np.abs(edges)))
    grid = geometry.volume
    yy, xx = np.meshgrid(grid.y_centers(), grid.x_centers(), indexing="ij")
    return torch.as_tensor(np.hypot(xx, yy) <= radius, dtype=torch.float32)


def _fbp_parallel(
    geometry: Parallel2D | Parallel3D,
    sino: torch.Tensor,
    filter: str,
    d_theta: np.ndarray,
    scan_range: float,
) -> torch.Tensor:
    col_spacing = (
        geometry.det_spacing if isinstance(geometry, Parallel2D) else geometry.det_spacing[1]
    )
    n_cols = sino.shape[-1]
    t = (np.arange(n_cols) - (n_cols - 1) / 2.0) * col_spacing - geometry.axis_u()
    if scan_range < math.pi * 0.99:
        # a limited arc is weighted up to one coverage (as ASTRA does), which keeps the mean
        # attenuation: the low frequencies are seen from every measured direction but only
        # arc/pi of them are measured
        redundancy = np.full((len(d_theta), n_cols), math.pi / scan_range)
    else:  # parallel rays repeat every pi: each line's measurements share a weight of one
        redundancy = parallel_redundancy(geometry.angles_array(), t, col_spacing)
    # applied before the ramp filter: the weights may vary along the detector
    red = torch.as_tensor(redundancy * d_theta[:, None], dtype=torch.float32, device=sino.device)
    weighted = sino * (red if sino.ndim == 2 else red[:, None, :])
    weighted, wide = _centred_on_axis(weighted, geometry, t, col_spacing)
    q = _filter_rows(weighted, col_spacing, filter, _footprint(geometry, col_spacing))
    if isinstance(geometry, Parallel3D):
        q = _average_rows(q, geometry.volume.voxel_size[0] / geometry.det_spacing[0])
    return backproject(q, _plan(wide, col_spacing))


def _plan(geometry: Geometry, col_spacing: float) -> BackprojectionPlan:
    """Kernel parameters: detector column / row of a voxel (see ``_backproject``)."""
    angles = geometry.angles_array()
    grid = geometry.volume
    n_cols = geometry.det_count if isinstance(geometry, Parallel2D | Fan2D) else geometry.det_cols
    divergent = isinstance(geometry, Fan2D | Cone3D)
    mag = geometry.magnification if isinstance(geometry, Fan2D | Cone3D) else 1.0
    rows = {}
    if isinstance(geometry, Parallel3D | Cone3D):
        rows = {
            "row_scale": mag / geometry.det_spacing[0],
            "row_offset": (geometry.det_rows - 1) / 2.0,
        }
    return BackprojectionPlan(
        cos=np.cos(angles),
        sin=np.sin(angles),
        xs=grid.x_centers(),
        ys=grid.y_centers(),
        zs=grid.z_centers() if grid.ndim == 3 else np.zeros(0),
        col_scale=mag / col_spacing,
        col_offset=(n_cols - 1) / 2.0 + geometry.center_offset,
        source_origin=geometry.source_origin if divergent else 0.0,  # type: ignore[union-attr]
        **rows,
    )


def _fbp_divergent(
    geometry: Fan2D | Cone3D,
    sino: torch.Tensor,
    filter: str,
    d_theta: np.ndarray,
    scan_range: float,
) -> torch.Tensor:
    dev = sino.device
    d_so = geometry.source_origin
    mag = geometry.magnification
    col_spacing = geometry.det_spacing if isinstance(geometry, Fan2D) else geometry.det_spacing[1]
    n_cols = sino.shape[-1]
    cols_world = (np.arange(n_cols) - (n_cols - 1) / 2.0) * col_spacing - geometry.axis_u()
    u_virtual = cols_world / mag  # on a detector through the rotation axis
    angles = geometry.angles_array()

    # cosine pre-weighting on the virtual detector
    if isinstance(geometry, Fan2D):
        pre = d_so / np.sqrt(d_so**2 + u_virtual**2)
    else:
        v_virtual = geometry.det_row_centers() / mag
        pre = d_so / np.sqrt(d_so**2 + u_virtual[None, :] ** 2 + v_virtual[:, None] ** 2)
    weighted = sino * torch.as_tensor(pre, dtype=torch.float32, device=dev)

    # redundancy: 1/2 for a full turn, Parker for a short scan
    gamma = np.arctan(u_virtual / d_so)
    max_fan = float(np.max(np.abs(gamma)))
    if np.ptp(angles) == 0:  # views at one angle share nothing (Parker's ramp would zero them)
        redundancy = np.ones((1, n_cols))
    elif scan_range >= 2.0 * math.pi * 0.99:
        # the conjugate of (beta, gamma) is (beta + pi - 2 gamma, -gamma): mirrored about the
        # axis on the virtual detector, as in parallel beam (1/2 each on a centred detector)
        across = offset_detector_weights(u_virtual, col_spacing / mag)
        redundancy = np.broadcast_to(across * (2.0 * math.pi / scan_range), (angles.size, n_cols))
    else:  # below pi + fan angle no weighting is exact; Parker's is still the least bad
        redundancy = parker_weights(angles, gamma, scan_range, max_fan)
        if scan_range < math.pi:  # a limited arc: scaled to one coverage, as in parallel beam
            redundancy = redundancy * (math.pi / scan_range)
    red = torch.as_tensor(redundancy * d_theta[:, None], dtype=torch.float32, device=dev)
    weighted = weighted * (red if weighted.ndim == 2 else red[:, None, :])
    weighted, wide = _centred_on_axis(weighted, geometry, u_virtual, col_spacing / mag)
    q = _filter_rows(weighted, col_spacing / mag, filter, _footprint(geometry, col_spacing / mag))
    if isinstance(geometry, Cone3D):
        q = _average_rows(q, geometry.volume.voxel_size[0] * mag / geometry.det_spacing[0])
    return backproject(q, _plan(wide, col_spacing))


def _average_rows(q: torch.Tensor, footprint: float) -> torch.Tensor:
    """3D data (angles, rows, cols): average over ``footprint`` detector rows (a box, applied as
    sinc(f * footprint) on the edge-padded row axis) when a voxel is taller than a row, for the
    same reason as the in-plane footprint of ``ramp_filter``."""
    if footprint <= 1.001:
        return q
    n_rows = q.shape[-2]
    n_pad = max(16, 1 << int(math.ceil(math.log2(2 * n_rows))))
    response = np.sinc(np.fft.rfftfreq(n_pad) * footprint)
    # padded with the edge rows, not zeros (the filter is circular: the last row's copies follow
    # it, the first row's precede row 0), so an object taller than the detector keeps its value
    # in the edge slices
    extra = n_pad - n_rows
    after = extra // 2
    index = np.concatenate(
        [np.arange(n_rows), np.full(after, n_rows - 1), np.zeros(extra - after, dtype=np.int64)]
    )
    if q.device.type == "cpu":
        padded = q.numpy()[..., index, :]
        spectrum = scipy.fft.rfft(padded, axis=-2)
        out = scipy.fft.irfft(spectrum * response[:, None], n=n_pad, axis=-2)[..., :n_rows, :]
        return torch.from_numpy(np.ascontiguousarray(out, dtype=np.float32))
    resp = torch.as_tensor(response, dtype=torch.float32, device=q.device)[:, None]
    spectrum_t = torch.fft.rfft(q[..., torch.as_tensor(index, device=q.device), :], dim=-2)
    return torch.fft.irfft(spectrum_t * resp, n=n_pad, dim=-2)[..., :n_rows, :]


def _footprint(geometry: Geometry, spacing_at_axis: float) -> float:
    """Detector bins (at the rotation axis) an in-plane voxel spans: > 1 for coarse grids."""
    voxel = float(min(geometry.volume.voxel_size[-2:]))
    return voxel / spacing_at_axis
