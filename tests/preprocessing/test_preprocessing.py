"""Flat/dark correction, -log, zinger removal and centre-of-rotation estimation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from algorithms.geometry import Cone3D, Fan2D, Parallel2D, Parallel3D, VolumeGrid
from algorithms.phantoms.analytic import Ellipse, Ellipsoid, Polygon, line_integrals
from algorithms.preprocessing import (
    estimate_center_offset,
    flat_dark_correct,
    minus_log,
    preprocess,
    remove_zingers,
)
from algorithms.rays import ray_bundle


def test_flat_dark_and_log_recover_line_integrals(rng) -> None:
    p = rng.uniform(0.0, 3.0, size=(10, 4, 6))
    dark = rng.uniform(90, 110, size=(5, 4, 6))  # a stack of dark frames
    gain = rng.uniform(0.8, 1.2, size=(4, 6))
    flat = dark.mean(axis=0) + 1e4 * gain
    raw = dark.mean(axis=0) + 1e4 * gain * np.exp(-p)
    np.testing.assert_allclose(preprocess(raw, flat, dark.mean(axis=0)), p, atol=1e-4)
    # a stack of flats reduces to its median frame
    t = flat_dark_correct(raw, np.stack([flat, flat, flat * 1.5]), dark)
    np.testing.assert_allclose(-np.log(t), p, atol=1e-2)


def test_minus_log_clips_non_positive_values() -> None:
    out = minus_log(np.array([[1.0, 0.0, -2.0, np.nan, 0.5]]), min_transmission=1e-3)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, [[0.0, -np.log(1e-3), -np.log(1e-3), -np.log(1e-3), np.log(2)]])
    with pytest.raises(ValueError, match="min_transmission"):
        minus_log(np.ones((2, 2)), min_transmission=0.0)


def test_flat_with_wrong_shape_is_rejected() -> None:
    with pytest.raises(ValueError, match="flat"):
        flat_dark_correct(np.ones((3, 4, 5)), np.ones((4, 4)))


def test_remove_zingers_repairs_spikes_only(rng) -> None:
    x = np.linspace(0, 2 * np.pi, 64)
    clean = (np.sin(x)[None, :] * np.cos(x[:48])[:, None] + 2.0).astype(np.float32)
    noisy = clean + rng.normal(0, 0.01, clean.shape).astype(np.float32)
    spikes = [(3, 10), (20, 40), (47, 63)]
    dirty = noisy.copy()
    for r, c in spikes:
        dirty[r, c] += 5.0
    fixed, found = remove_zingers(dirty)
    assert 3 <= found <= 10
    for r, c in spikes:
        assert abs(fixed[r, c] - clean[r, c]) < 0.1
    untouched = np.ones_like(dirty, dtype=bool)
    for r, c in spikes:
        untouched[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2] = False
    assert np.mean(fixed[untouched] == dirty[untouched]) > 0.99
    # 3D: filtered within each projection
    smooth = np.broadcast_to(clean[:, None, :16], (48, 16, 16)).copy()
    smooth += rng.normal(0, 0.01, smooth.shape).astype(np.float32)
    smooth[5, 7, 3] += 4.0
    smooth[30, 0, 15] -= 3.0
    cube, found3 = remove_zingers(smooth)
    assert found3 == 2 and cube.shape == (48, 16, 16)
    assert abs(cube[5, 7, 3] - clean[5, 3]) < 0.05


SHAPES = [
    Ellipse((6.0, -3.0), (16.0, 10.0), 25.0, 1.0),
    Ellipse((-9.0, 8.0), (4.0, 6.0), -10.0, 0.5),
    Polygon(((-16.0, -16.0), (-5.0, -16.0), (-16.0, -5.0)), 1.0),
]
GRID = VolumeGrid(shape=(64, 64), voxel_size=(1.0, 1.0))


def _noisy_sinogram(geometry, rng, eta: float = 0.01) -> np.ndarray:
    origins, directions = ray_bundle(geometry)
    p = line_integrals(SHAPES, origins, directions)
    e = rng.standard_normal(p.shape)
    return p + eta * np.linalg.norm(p) / np.linalg.norm(e) * e  # relative noise eta


@pytest.mark.parametrize(
    "offset,count,stop_deg",
    [(-3.3, 90, 180), (0.0, 90, 180), (2.75, 60, 180), (7.4, 90, 180), (-5.6, 120, 360)],
)
def test_center_offset_is_found_within_half_a_pixel(offset, count, stop_deg, rng) -> None:
    angles = tuple(math.radians(stop_deg * k / count) for k in range(count))
    truth = Parallel2D(angles=angles, det_count=80, center_offset=offset, volume=GRID)
    sino = _noisy_sinogram(truth, rng)
    estimate = estimate_center_offset(sino, truth.with_center_offset(0.0))
    assert abs(estimate - offset) <= 0.5


def test_center_offset_in_parallel3d(rng) -> None:
    grid = VolumeGrid(shape=(6, 48, 48), voxel_size=(1.0, 1.0, 1.0))
    angles = tuple(math.radians(180 * k / 72) for k in range(72))
    truth = Parallel3D(angles=angles, det_rows=6, det_cols=60, center_offset=-2.4, volume=grid)
    shapes = [Ellipsoid((4.0, -2.0, 0.0), (12.0, 7.0, 5.0), (30.0, 0.0, 0.0), 1.0)]
    origins, directions = ray_bundle(truth)
    p = line_integrals(shapes, origins, directions)
    p += 0.01 * p.std() * rng.standard_normal(p.shape)
    assert abs(estimate_center_offset(p, truth.with_center_offset(0.0)) + 2.4) <= 0.5


@pytest.mark.parametrize(
    "offset,stop_deg,count,tolerance",
    [
        (-3.3, 360.0, 120, 0.5),
        (1.7, 360.0, 120, 0.5),
        (6.25, 360.0, 120, 0.5),
        # short scans, 180 degrees plus the fan angle (about 30 degrees) and a little more: only
        # the rays whose conjugates fall inside the arc are compared
        (-3.3, 230.0, 115, 0.1),
        (2.6, 200.0, 115, 0.1),
    ],
)
def test_fan_center_offset_from_conjugate_rays(offset, stop_deg, count, tolerance, rng) -> None:
    angles = tuple(math.radians(stop_deg * k / count) for k in range(count))
    truth = Fan2D(
        angles=angles,
        det_count=100,
        source_origin=100.0,
        origin_detector=50.0,
        center_offset=offset,
        volume=GRID,
    )
    sino = _noisy_sinogram(truth, rng)
    estimate = estimate_center_offset(sino, truth.with_center_offset(0.0))
    assert abs(estimate - offset) <= tolerance


def test_cone_center_offset_from_the_central_row(rng) -> None:
    grid = VolumeGrid(shape=(8, 64, 64), voxel_size=(1.0, 1.0, 1.0))
    truth = Cone3D(
        angles=tuple(math.radians(3.0 * k) for k in range(120)),
        det_rows=8,
        det_cols=100,
        source_origin=100.0,
        origin_detector=50.0,
        center_offset=-2.4,
        volume=grid,
    )
    shapes = [Ellipsoid((4.0, -2.0, 0.0), (16.0, 9.0, 5.0), (30.0, 0.0, 0.0), 1.0)]
    origins, directions = ray_bundle(truth)
    p = line_integrals(shapes, origins, directions)
    p += 0.01 * p.std() * rng.standard_normal(p.shape)
    assert abs(estimate_center_offset(p, truth.with_center_offset(0.0)) + 2.4) <= 0.5


def test_center_estimation_rejects_what_it_cannot_do() -> None:
    fan = Fan2D(
        angles=tuple(np.linspace(0, 0.8 * np.pi, 20)),
        det_count=8,
        source_origin=100,
        origin_detector=50,
        volume=GRID,
    )
    with pytest.raises(ValueError, match="half turn"):
        estimate_center_offset(np.zeros((20, 8)), fan)
    sparse = Parallel2D(angles=tuple(np.linspace(0, 1.0, 10)), det_count=8, volume=GRID)
    with pytest.raises(ValueError, match="180"):
        estimate_center_offset(np.zeros((10, 8)), sparse)
    ok = Parallel2D(
        angles=tuple(np.linspace(0, np.pi, 10, endpoint=False)), det_count=8, volume=GRID
    )
    with pytest.raises(ValueError, match="shape"):
        estimate_center_offset(np.zeros((10, 9)), ok)
    with pytest.raises(ValueError, match="NaN"):
        estimate_center_offset(np.full((10, 8), np.nan), ok)
