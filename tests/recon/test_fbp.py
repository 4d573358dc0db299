"""FBP / FDK scaling and geometry handling against exact analytic projections of disks and balls."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from algorithms.geometry import Cone3D, Fan2D, Parallel2D, Parallel3D, VolumeGrid
from algorithms.phantoms.analytic import Ellipse, Ellipsoid, line_integrals
from algorithms.rays import ray_bundle
from algorithms.recon._backproject import _backproject_numba, _backproject_torch
from algorithms.recon.fbp import FILTERS, _plan, fbp, parker_weights

GRID2 = VolumeGrid(shape=(48, 48), voxel_size=(1.0, 1.0))
DISK = [Ellipse(center=(4.0, -3.0), axes=(14.0, 14.0), value=1.0)]


def _angles(count: int, stop: float, endpoint: bool = False) -> tuple[float, ...]:
    return tuple(np.linspace(0.0, stop, count, endpoint=endpoint))


def _disk_stats(image: np.ndarray, grid: VolumeGrid) -> tuple[float, float]:
    yy, xx = np.meshgrid(grid.y_centers(), grid.x_centers(), indexing="ij")
    r = np.hypot(xx - 4.0, yy + 3.0)
    return float(image[r < 10].mean()), float(np.abs(image[(r > 17) & (r < 22)]).mean())


@pytest.mark.parametrize("filter_name", FILTERS)
def test_fbp_parallel_disk_has_unit_attenuation(filter_name):
    geometry = Parallel2D(angles=_angles(120, np.pi), volume=GRID2, det_count=72, center_offset=1.5)
    sino = line_integrals(DISK, *ray_bundle(geometry))
    inside, outside = _disk_stats(fbp(geometry, sino, filter=filter_name).numpy(), GRID2)
    assert abs(inside - 1.0) < 0.02 and outside < 0.03


def test_fbp_parallel_full_turn_and_detector_spacing():
    geometry = Parallel2D(
        angles=_angles(90, 2 * np.pi), volume=GRID2, det_count=40, det_spacing=1.8
    )
    inside, outside = _disk_stats(
        fbp(geometry, line_integrals(DISK, *ray_bundle(geometry))).numpy(), GRID2
    )
    assert abs(inside - 1.0) < 0.02 and outside < 0.03


@pytest.mark.parametrize(
    "angles",
    [
        _angles(180, 2 * np.pi),
        _angles(150, np.pi + 0.8, endpoint=True),
        tuple(-np.linspace(0, np.pi + 0.8, 150)),
    ],
    ids=["full", "short", "short-clockwise"],
)
def test_fbp_fan_beam_disk_full_and_short_scan(angles):
    geometry = Fan2D(
        angles=angles,
        volume=GRID2,
        det_count=96,
        source_origin=120.0,
        origin_detector=60.0,
        center_offset=-0.7,
    )
    image = fbp(geometry, line_integrals(DISK, *ray_bundle(geometry)), filter="hann").numpy()
    inside, outside = _disk_stats(image, GRID2)
    assert abs(inside - 1.0) < 0.02 and outside < 0.03


def test_parker_weights_sum_to_one_over_conjugate_rays():
    max_fan = 0.3
    angles = np.linspace(0.0, np.pi + 2 * max_fan, 400)
    gamma = np.linspace(-max_fan, max_fan, 7)
    w = parker_weights(angles, gamma, np.pi + 2 * max_fan, max_fan)
    # the conjugate of (beta, gamma) in our frame is (beta + pi - 2 gamma, -gamma)
    for k, g in enumerate(gamma[1:-1], start=1):
        beta = angles[40]
        conj = np.interp(beta + np.pi - 2 * g, angles, w[:, len(gamma) - 1 - k])
        assert abs(w[40, k] + conj - 1.0) < 0.02


GRID3 = VolumeGrid(shape=(20, 24, 24), voxel_size=(1.0, 1.0, 1.0))
BALL = [Ellipsoid(center=(2.0, -1.0, 1.0), axes=(7.0, 7.0, 7.0), value=1.0)]


def _ball_mean(image: np.ndarray) -> float:
    zz, yy, xx = np.meshgrid(GRID3.z_centers(), GRID3.y_centers(), GRID3.x_centers(), indexing="ij")
    return float(image[np.sqrt((xx - 2) ** 2 + (yy + 1) ** 2 + (zz - 1) ** 2) < 4.5].mean())


def test_fbp_parallel3d_and_fdk_ball():
    par = Parallel3D(
        angles=_angles(60, np.pi), volume=GRID3, det_rows=26, det_cols=36, det_spacing=(0.8, 1.0)
    )
    cone = Cone3D(
        angles=_angles(90, 2 * np.pi),
        volume=GRID3,
        det_rows=40,
        det_cols=48,
        source_origin=80.0,
        origin_detector=40.0,
    )
    for geometry in (par, cone):
        image = fbp(geometry, line_integrals(BALL, *ray_bundle(geometry))).numpy()
        assert image.shape == GRID3.shape
        assert abs(_ball_mean(image) - 1.0) < 0.03, type(geometry).__name__


def test_torch_and_numba_backprojection_agree(rng):
    fan = Fan2D(
        angles=_angles(30, 2 * np.pi),
        volume=GRID2,
        det_count=64,
        source_origin=90.0,
        origin_detector=30.0,
    )
    cone = Cone3D(
        angles=_angles(12, 2 * np.pi),
        volume=GRID3,
        det_rows=30,
        det_cols=40,
        source_origin=80.0,
        origin_detector=40.0,
    )
    for geometry, shape in ((fan, (30, 64)), (cone, (12, 30, 40))):
        q = torch.tensor(rng.standard_normal(shape), dtype=torch.float32)
        plan = _plan(geometry, 1.0)
        a, b = _backproject_numba(q, plan), _backproject_torch(q, plan)
        assert torch.allclose(a, b, atol=1e-3 * float(a.abs().max()))


def test_fbp_rejects_bad_input():
    geometry = Parallel2D(angles=_angles(10, np.pi), volume=GRID2, det_count=72)
    with pytest.raises(ValueError, match="filter"):
        fbp(geometry, np.zeros((10, 72)), filter="butterworth")
    with pytest.raises(ValueError, match="shape"):
        fbp(geometry, np.zeros((10, 70)))
    bad = np.zeros((10, 72))
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fbp(geometry, bad)


def test_fbp_circle_masks_outside_the_field_of_view():
    par = Parallel2D(angles=_angles(60, np.pi), volume=GRID2, det_count=40)  # FOV radius 19.5 < 24
    fan = Fan2D(
        angles=_angles(90, 2 * np.pi),
        volume=GRID2,
        det_count=60,
        source_origin=100.0,
        origin_detector=50.0,
    )
    for geometry, radius in ((par, 19.5), (fan, 100.0 * np.sin(np.arctan(29.5 / 1.5 / 100.0)))):
        sino = line_integrals(DISK, *ray_bundle(geometry))
        plain, masked = fbp(geometry, sino).numpy(), fbp(geometry, sino, circle=True).numpy()
        yy, xx = np.meshgrid(GRID2.y_centers(), GRID2.x_centers(), indexing="ij")
        r = np.hypot(xx, yy)
        assert np.all(masked[r > radius + 1e-6] == 0) and np.abs(plain[r > radius + 1]).max() > 0
        assert np.array_equal(masked[r < radius - 1e-6], plain[r < radius - 1e-6])
