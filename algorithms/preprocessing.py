"""Pre-processing of raw projections: flat/dark correction, -log, zinger removal, centre of rotation.

Arrays are numpy, projections laid out ``(angles, detector)`` or ``(angles, rows, cols)``.
``estimate_center_offset`` returns the offset of the rotation axis from the detector centre in
detector pixels, positive towards increasing column index (contract §1), i.e. the axis projects
onto column (n - 1)/2 + offset.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from algorithms.geometry import Cone3D, Fan2D, Geometry, Parallel2D, Parallel3D, VolumeGrid
from algorithms.rays import ray_bundle


def _reference(frames: np.ndarray | None, frame_shape: tuple[int, ...], name: str) -> np.ndarray:
    """A single flat or dark frame: the median of a stack (k, *frame) or the frame itself."""
    if frames is None:
        return np.zeros(frame_shape, dtype=np.float64)
    arr = np.asarray(frames, dtype=np.float64)
    if arr.shape == frame_shape:
        return arr
    if arr.ndim == len(frame_shape) + 1 and arr.shape[1:] == frame_shape:
        return np.median(arr, axis=0)
    raise ValueError(f"{name} has shape {arr.shape}; expected {frame_shape} or (k, *{frame_shape})")


def flat_dark_correct(
    data: np.ndarray,
    flat: np.ndarray,
    dark: np.ndarray | None = None,
    min_denominator: float = 1e-6,
) -> np.ndarray:
    """Transmission (data - dark) / (flat - dark), float32, same shape as ``data``.

    ``flat`` / ``dark``: one frame shaped like a projection, or a stack of them (median taken).
    Pixels where flat <= dark get the denominator ``min_denominator`` (dead pixels stay finite).
    """
    raw = np.asarray(data, dtype=np.float64)
    if raw.ndim < 2:
        raise ValueError(f"projections need shape (angles, detector[, cols]), got {raw.shape}")
    frame = raw.shape[1:]
    flat_frame = _reference(flat, frame, "flat")
    dark_frame = _reference(dark, frame, "dark")
    denominator = np.maximum(flat_frame - dark_frame, min_denominator)
    return ((raw - dark_frame) / denominator).astype(np.float32)


def minus_log(transmission: np.ndarray, min_transmission: float = 1e-6) -> np.ndarray:
    """Line integrals -log(T), float32; values below ``min_transmission`` (including zero, negative
    or NaN counts) are clipped to it first, so the result is finite."""
    if min_transmission <= 0:
        raise ValueError(f"min_transmission must be positive, got {min_transmission}")
    t = np.nan_to_num(np.asarray(transmission, dtype=np.float64), nan=min_transmission)
    return (-np.log(np.clip(t, min_transmission, None))).astype(np.float32)


def remove_zingers(
    data: np.ndarray, size: int = 3, threshold: float | None = None, sigmas: float = 6.0
) -> tuple[np.ndarray, int]:
    """Replace isolated outliers (zingers, dead or hot pixels) by the local median.

    The median filter runs over (angle, detector) for a 2D sinogram and within each projection
    (rows, cols) for 3D data. A pixel is an outlier when it differs from the median by more than
    ``threshold`` (data units) or, when ``threshold`` is None, by more than ``sigmas`` robust
    standard deviations (1.4826 * median |residual| over the non-zero residuals). Returns (cleaned float32, outliers found).
    """
    arr = np.asarray(data, dtype=np.float32)
    if size < 2:
        raise ValueError(f"median filter size must be >= 2, got {size}")
    footprint = (size, size) if arr.ndim == 2 else (1,) * (arr.ndim - 2) + (size, size)
    med = ndimage.median_filter(arr, size=footprint, mode="nearest")
    residual = arr - med
    if threshold is None:
        # the pixel is often its own median (residual exactly 0): take the scale from the rest
        moving = np.abs(residual[residual != 0])
        mad = float(np.median(moving)) if moving.size else 0.0
        threshold = sigmas * 1.4826 * mad if mad > 0 else float(np.finfo(np.float32).tiny)
    outliers = np.abs(residual) > threshold
    return np.where(outliers, med, arr).astype(np.float32), int(outliers.sum())


def preprocess(
    data: np.ndarray,
    flat: np.ndarray | None = None,
    dark: np.ndarray | None = None,
    zingers: bool = False,
    min_transmission: float = 1e-6,
) -> np.ndarray:
    """Raw counts -> line integrals: optional zinger removal on the raw counts, flat/dark
    correction and -log. Without ``flat``, ``data`` must already be line integrals and only the
    zinger removal (if asked) is applied."""
    arr = np.asarray(data, dtype=np.float32)
    if zingers:
        arr, _ = remove_zingers(arr)
    if flat is None:
        if dark is not None:
            raise ValueError("a dark field without a flat field cannot be applied")
        return arr
    return minus_log(flat_dark_correct(arr, flat, dark), min_transmission)


# --- centre of rotation -------------------------------------------------------------------------


def _checked(sinogram: np.ndarray, geometry: Geometry) -> np.ndarray:
    arr = np.asarray(sinogram, dtype=np.float64)
    if arr.shape != tuple(geometry.data_shape):
        raise ValueError(
            f"data shape {arr.shape} disagrees with the geometry {geometry.data_shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError("the sinogram holds NaN or Inf")
    return arr


def _parallel_sinogram(arr: np.ndarray) -> np.ndarray:
    """A 2D (angles, cols) parallel-beam sinogram: 3D projections summed over rows (the parallel
    projection of the z-integrated object, which shares the rotation axis)."""
    return arr.sum(axis=1) if arr.ndim == 3 else arr


def _central_fan(arr: np.ndarray, geometry: Fan2D | Cone3D) -> tuple[np.ndarray, Fan2D]:
    """The fan-beam sinogram of the mid-plane: a cone's central detector row(s) (mean of the two
    middle rows for an even count, a small-cone-angle approximation)."""
    if isinstance(geometry, Fan2D):
        return arr, geometry
    rows = arr.shape[1]
    mid = arr[:, rows // 2] if rows % 2 else 0.5 * (arr[:, rows // 2 - 1] + arr[:, rows // 2])
    fan = Fan2D(
        angles=geometry.angles,
        det_count=geometry.det_cols,
        det_spacing=geometry.det_spacing[1],
        source_origin=geometry.source_origin,
        origin_detector=geometry.origin_detector,
        volume=VolumeGrid(
            shape=geometry.volume.shape[1:], voxel_size=geometry.volume.voxel_size[1:]
        ),
    )
    return mid, fan


def _half_turn(angles: np.ndarray) -> np.ndarray:
    """Indices of the angles forming one half turn [t0, t0 + pi), sorted, evenly spaced."""
    rel = np.mod(angles - angles.min(), 2 * np.pi)
    order = np.argsort(rel)
    rel = rel[order]
    keep = rel < np.pi - 1e-9
    idx, rel = order[keep], rel[keep]
    if len(idx) < 8:
        raise ValueError("centre estimation needs at least 8 angles in a half turn")
    steps = np.diff(rel)
    step = float(np.median(steps))
    if np.max(np.abs(steps - step)) > 0.05 * step or abs(rel[-1] + step - np.pi) > 0.5 * step:
        raise ValueError("centre estimation needs evenly spaced angles covering 180 degrees")
    return idx


def _shift_rows(rows: np.ndarray, shift: float) -> np.ndarray:
    """Rows shifted by ``shift`` pixels towards increasing index (band-limited Fourier shift on
    edge-padded rows, so fractional shifts keep their high frequencies)."""
    n = rows.shape[1]
    pad = n // 2 + int(abs(shift)) + 2
    padded = np.pad(rows, ((0, 0), (pad, pad)), mode="edge")
    freq = np.fft.rfftfreq(padded.shape[1])
    spectrum = np.fft.rfft(padded, axis=1) * np.exp(-2j * np.pi * freq * shift)
    return np.fft.irfft(spectrum, n=padded.shape[1], axis=1)[:, pad : pad + n]


def _wedge_mask(n_rows: int, n_cols: int, ratio: float, drop: int) -> np.ndarray:
    """Fourier region a consistent 360-degree sinogram leaves (nearly) empty: |k| > pi ratio |j|.

    k counts angular cycles per turn, j detector cycles per detector width; an object inside the
    radius ``ratio`` * (half the detector width) has p_hat(k, j) ~ J_k(pi ratio j), which is
    negligible for |k| > pi ratio |j| (so the band around k = 0 below ``drop`` is left out)."""
    k = np.abs(np.fft.fftfreq(n_rows) * n_rows)[:, None]
    j = np.abs(np.fft.fftfreq(n_cols) * n_cols)[None, :]
    return ((k > np.pi * ratio * j + 1) & (k > drop)).astype(np.float64)


def _vo_metric(half: np.ndarray, flipped: np.ndarray, offset: float, mask: np.ndarray) -> float:
    # the row at theta + pi is the row at theta mirrored about the axis column (n-1)/2 + offset:
    # M(c) = S(n - 1 + 2 offset - c) = flipped(c - 2 offset)
    stitched = np.vstack([half, _shift_rows(flipped, 2.0 * offset)])
    return float(np.mean(np.abs(np.fft.fft2(stitched)) * mask))


def estimate_center_offset(
    sinogram: np.ndarray,
    geometry: Geometry,
    search_range: float | None = None,
    ratio: float = 0.5,
    method: str = "auto",
) -> float:
    """Offset of the rotation axis from the detector centre (detector pixels, contract sign).

    Parallel beam (``parallel2d``; ``parallel3d`` projections summed over rows): Vo et al.'s
    Fourier method (Opt. Express 22, 2014). The half-turn sinogram S and its mirror about a
    candidate axis, stacked, form a 360-degree sinogram that is consistent only at the right axis;
    an inconsistent one spreads energy into the Fourier double wedge a compact object leaves
    empty. Angles must cover a half turn evenly (a full turn is fine: its first half is used);
    ``ratio`` is the object radius over half the detector width.

    Fan beam (``fan2d``; ``cone3d`` through its central detector row): conjugate rays. Every ray
    of a full-turn scan is measured twice, from two source positions; at the right offset the
    sinogram interpolated at each ray's conjugate (view, column) matches the ray's own value, so
    the mean squared mismatch is minimised. A full turn uses every ray; a short scan (at least a
    half turn, e.g. 180 degrees plus the fan angle) the rays whose conjugate lies inside the arc.

    ``method="conjugate"`` (parallel beams over a full turn): conjugate rays as for fan beams,
    view theta against theta + pi mirrored about the candidate axis, the mismatch normalised by
    the signal compared. Unlike Vo's method it needs no untruncated projection, so it serves
    offset-detector ("half-acquisition") scans, where the object reaches past the short side.

    The metric is scanned in half-pixel steps over ``[-search_range, search_range]`` (default a
    quarter of the detector) and refined by golden-section search. ``sinogram`` holds line
    integrals shaped like ``geometry.data_shape``; ``geometry.center_offset`` is ignored.
    """
    arr = _checked(sinogram, geometry)
    if isinstance(geometry, Parallel2D | Parallel3D) and method == "conjugate":
        metric = _parallel_conjugate_objective(_parallel_sinogram(arr), geometry.angles_array())
        n_cols = arr.shape[-1]
    elif isinstance(geometry, Parallel2D | Parallel3D):
        metric = _vo_objective(_parallel_sinogram(arr), geometry.angles_array(), ratio)
        n_cols = arr.shape[-1]
    else:
        fan_sino, fan = _central_fan(arr, geometry)
        metric = _conjugate_objective(fan_sino, fan, normalised=method == "conjugate")
        n_cols = fan.det_count
    limit = float(search_range if search_range is not None else n_cols / 4)
    candidates = np.arange(-limit, limit + 0.25, 0.5)
    values = np.array([metric(c) for c in candidates])
    best = int(np.argmin(values))
    lo = candidates[max(best - 1, 0)]
    hi = candidates[min(best + 1, len(candidates) - 1)]
    return _golden_section(metric, lo, hi, tol=0.01)


def _vo_objective(sino2d: np.ndarray, angles: np.ndarray, ratio: float):  # noqa: ANN202
    half = sino2d[_half_turn(angles)]
    half = half - np.median(half[:, [0, -1]])  # remove a constant background offset
    n_rows, n_cols = half.shape
    flipped = half[:, ::-1]
    drop = max(1, min(20, int(np.ceil(0.05 * 2 * n_rows))))
    mask = _wedge_mask(2 * n_rows, n_cols, ratio, drop)
    return lambda offset: _vo_metric(half, flipped, offset, mask)


SIGNAL_FLOOR = 0.01  # of the mean squared datum: an overlap with less signal tells nothing


def _relative_mismatch(own: np.ndarray, conj: np.ndarray, floor: float) -> float:
    """Sum of squared differences over the signal compared; 1 (no match) when the overlap holds
    (almost) no signal, so an overlap of air alone cannot look like a perfect fit."""
    signal = float(np.sum(own**2 + conj**2))
    if signal < floor:
        return 1.0
    return float(np.sum((own - conj) ** 2)) / signal


def _parallel_conjugate_objective(sino: np.ndarray, angles: np.ndarray):  # noqa: ANN202
    """Full-turn parallel beam: p(theta + pi, u) = p(theta, 2 axis - u), compared where both
    columns are on the detector, relative to the signal there (so an overlap of air alone, which
    a wide search over half-acquisition offsets reaches, scores 1, not 0)."""
    rel = np.mod(angles - angles.min(), 2 * np.pi)
    order = np.argsort(rel)
    ext_angles = np.append(rel[order], rel[order][0] + 2 * np.pi)
    ext_sino = np.vstack([sino[order], sino[order][:1]])
    gaps = np.diff(ext_angles)
    if len(angles) < 16 or gaps.max() > np.deg2rad(15.0):  # views at theta + pi interpolated
        raise ValueError(
            "parallel conjugate-ray centre estimation needs a full turn of angles "
            "(at least 16, no gap over 15 degrees)"
        )
    target = np.mod(rel + np.pi, 2 * np.pi)
    view = np.interp(target, ext_angles, np.arange(len(ext_angles)))
    v0 = np.clip(np.floor(view).astype(np.int64), 0, len(ext_angles) - 2)
    wv = (view - v0)[:, None]
    conj_rows = (1 - wv) * ext_sino[v0] + wv * ext_sino[v0 + 1]  # the views at theta + pi
    n_det = sino.shape[1]
    cols = np.arange(n_det, dtype=np.float64)
    floor = SIGNAL_FLOOR * float(np.mean(sino**2))

    def metric(offset: float) -> float:
        mirrored = 2.0 * ((n_det - 1) / 2.0 + offset) - cols
        ok = (mirrored >= 0) & (mirrored <= n_det - 1)
        if np.count_nonzero(ok) < max(4, 0.05 * n_det):
            return np.inf  # too few columns seen from both sides to judge this offset
        conj = np.stack([np.interp(mirrored[ok], cols, row) for row in conj_rows])
        own = sino[:, ok]
        return _relative_mismatch(own, conj, floor * own.size)

    return metric


def _conjugate_objective(sino: np.ndarray, fan: Fan2D, normalised: bool = False):  # noqa: ANN202
    angles = fan.angles_array()
    order = np.argsort(angles)
    sorted_angles = angles[order]
    sorted_sino = sino[order]
    span = sorted_angles[-1] - sorted_angles[0]
    step = float(np.median(np.diff(sorted_angles))) if len(angles) > 1 else 0.0
    if len(angles) < 16 or span + step < np.pi:
        raise ValueError("fan-beam centre estimation needs at least 16 angles over a half turn")
    if span + 1.5 * step >= 2 * np.pi - 1e-6:
        # a full turn is periodic in the view angle: append the first view one turn later
        ext_angles = np.append(sorted_angles, sorted_angles[0] + 2 * np.pi)
        ext_sino = np.vstack([sorted_sino, sorted_sino[:1]])
    else:  # a short scan: only rays whose conjugate view lies inside the arc take part
        ext_angles, ext_sino = sorted_angles, sorted_sino
    n_det = fan.det_count
    scale = float(np.abs(sino).mean()) or 1.0
    floor = SIGNAL_FLOOR * float(np.mean(sino**2))

    def metric(offset: float) -> float:
        g = fan.with_center_offset(offset)
        src, d = ray_bundle(g)  # (A, D, 2): origins are the source
        s_dot_d = np.einsum("adk,adk->ad", src, d)
        conj_src = src - 2.0 * s_dot_d[..., None] * d  # the other point on the source circle
        beta = np.arctan2(conj_src[..., 0], -conj_src[..., 1])
        s_b = np.stack([np.sin(beta), -np.cos(beta)], axis=-1)
        e_b = np.stack([np.cos(beta), np.sin(beta)], axis=-1)
        # the conjugate ray runs along -d from conj_src to that view's detector line
        t = (g.source_origin + g.origin_detector) / np.einsum("adk,adk->ad", s_b, d)
        u = g.axis_u() - t * np.einsum("adk,adk->ad", e_b, d)
        col = u / g.det_spacing + (n_det - 1) / 2.0
        rel = np.mod(beta - sorted_angles[0], 2 * np.pi) + sorted_angles[0]
        view = np.interp(rel, ext_angles, np.arange(len(ext_angles)))
        ok = (col >= 0) & (col <= n_det - 1) & (rel <= ext_angles[-1])
        v0 = np.clip(np.floor(view).astype(np.int64), 0, len(ext_angles) - 2)
        c0 = np.clip(np.floor(col).astype(np.int64), 0, n_det - 2)
        wv, wc = view - v0, col - c0
        conj = (
            (1 - wv) * (1 - wc) * ext_sino[v0, c0]
            + (1 - wv) * wc * ext_sino[v0, c0 + 1]
            + wv * (1 - wc) * ext_sino[v0 + 1, c0]
            + wv * wc * ext_sino[v0 + 1, c0 + 1]
        )
        if np.count_nonzero(ok) < 0.02 * ok.size:
            return np.inf  # too few measured conjugate pairs to judge this offset
        if normalised:  # relative to the signal compared (see _parallel_conjugate_objective)
            return _relative_mismatch(sino[ok], conj[ok], floor * np.count_nonzero(ok))
        return float(np.mean(((sino - conj)[ok] / scale) ** 2))

    return metric


def _golden_section(fn, lo: float, hi: float, tol: float) -> float:  # noqa: ANN001
    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = fn(c), fn(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = fn(c)
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = fn(d)
    return float((a + b) / 2.0)
