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


ELLIPSES = [
    Ellipse((6.0, -4.0), (40.0, 26.0), 20.0, 1.0),
    Ellipse((-10.0, 8.0), (10.0, 16.0), -10.0, 0.5),
    Ellipse((16.0, 14.0), (6.0, 6.0), 0.0, -0.6),
]


def _coarse_grid_fbp(geometry, binned, rng) -> tuple[float, float]:
    from algorithms.metrics import psnr
    from algorithms.phantoms.analytic import rasterize

    clean = line_integrals(ELLIPSES, *ray_bundle(geometry))
    noise = rng.standard_normal(clean.shape)
    noisy = clean + 0.02 * np.linalg.norm(clean) / np.linalg.norm(noise) * noise
    factor = clean.shape[-1] // binned.data_shape[-1]
    pooled = noisy.reshape(*noisy.shape[:-1], -1, factor).mean(axis=-1)
    truth = rasterize(ELLIPSES, geometry.volume, supersample=4)
    fine = fbp(geometry, noisy.astype(np.float32)).numpy()
    coarse = fbp(binned, pooled.astype(np.float32)).numpy()
    return psnr(truth, fine), psnr(truth, coarse)


@pytest.mark.parametrize("kind", ["parallel2d", "fan2d"])
def test_fbp_on_a_grid_coarser_than_the_detector_does_not_alias(kind, rng) -> None:
    """Voxels 4 detector pixels wide, noise 0.02: FBP of all pixels is as good as FBP of the
    same data binned to the voxel pitch (before the voxel-footprint average it was 5-10 dB worse:
    noise finer than the grid aliased into it)."""
    grid = VolumeGrid(shape=(48, 48), voxel_size=(2.0, 2.0))
    angles = _angles(120, 180.0 if kind == "parallel2d" else 360.0)

    def detector(count: int, spacing: float) -> Parallel2D | Fan2D:
        if kind == "parallel2d":
            return Parallel2D(angles=angles, det_count=count, det_spacing=spacing, volume=grid)
        return Fan2D(
            angles=angles,
            det_count=count,
            det_spacing=spacing * 1.5,  # magnification 1.5: the same pitch at the axis
            source_origin=300.0,
            origin_detector=150.0,
            volume=grid,
        )

    geometry, binned = detector(256, 0.5), detector(64, 2.0)
    fine, coarse = _coarse_grid_fbp(geometry, binned, rng)
    assert fine >= coarse - 0.5, (fine, coarse)


def test_fbp_parallel3d_with_slices_taller_than_rows_does_not_alias(rng) -> None:
    from algorithms.metrics import psnr
    from algorithms.phantoms.analytic import rasterize

    grid = VolumeGrid(shape=(12, 24, 24), voxel_size=(2.0, 2.0, 2.0))
    angles = _angles(60, 180.0)
    fine = Parallel3D(angles=angles, det_rows=48, det_cols=24, det_spacing=(0.5, 2.0), volume=grid)
    binned = Parallel3D(
        angles=angles, det_rows=12, det_cols=24, det_spacing=(2.0, 2.0), volume=grid
    )
    shapes = [Ellipsoid((2.0, -1.0, 1.0), (14.0, 10.0, 7.0), (20.0, 0.0, 0.0), 1.0)]
    clean = line_integrals(shapes, *ray_bundle(fine))
    noise = rng.standard_normal(clean.shape)
    noisy = clean + 0.02 * np.linalg.norm(clean) / np.linalg.norm(noise) * noise
    pooled = noisy.reshape(60, 12, 4, 24).mean(axis=2)
    truth = rasterize(shapes, grid, supersample=2)
    all_rows = psnr(truth, fbp(fine, noisy.astype(np.float32)).numpy())
    per_slice = psnr(truth, fbp(binned, pooled.astype(np.float32)).numpy())
    assert all_rows >= per_slice - 0.5, (all_rows, per_slice)


def test_fbp_over_a_limited_arc_keeps_the_attenuation_scale() -> None:
    """+-45 degrees: the views are weighted to one half turn (as ASTRA), so the image keeps most of
    the truth's scale (least-squares factor 0.79 here; with plain angle steps 0.40)."""
    from algorithms.phantoms.analytic import rasterize

    grid = VolumeGrid(shape=(64, 64), voxel_size=(1.0, 1.0))
    angles = tuple(np.deg2rad(np.arange(-45.0, 46.0, 1.5)))
    geometry = Parallel2D(angles=angles, det_count=96, volume=grid)
    shapes = [
        Ellipse(e.center, tuple(a / 2 for a in e.axes), e.angle_deg, e.value) for e in ELLIPSES
    ]
    data = line_integrals(shapes, *ray_bundle(geometry)).astype(np.float32)
    truth = rasterize(shapes, grid, supersample=4)
    image = fbp(geometry, data).numpy()
    scale = float((image * truth).sum() / (truth * truth).sum())
    assert 0.7 < scale < 1.15


def test_fbp_of_views_all_at_one_angle_is_not_zero() -> None:
    grid = VolumeGrid(shape=(32, 32), voxel_size=(1.0, 1.0))
    geometry = Parallel2D(angles=(0.3,) * 6, det_count=48, volume=grid)
    data = line_integrals([Ellipse((0.0, 0.0), (8.0, 8.0))], *ray_bundle(geometry))
    assert float(np.abs(fbp(geometry, data.astype(np.float32)).numpy()).max()) > 0


@pytest.mark.parametrize("count", [1, 4])
def test_fbp_fan_views_at_one_angle_are_not_zero(count: int) -> None:
    grid = VolumeGrid(shape=(32, 32), voxel_size=(1.0, 1.0))
    geometry = Fan2D(
        angles=(0.7,) * count, det_count=64, volume=grid, source_origin=64.0, origin_detector=32.0
    )
    data = line_integrals([Ellipse((0.0, 0.0), (8.0, 8.0))], *ray_bundle(geometry))
    assert float(np.abs(fbp(geometry, data.astype(np.float32)).numpy()).max()) > 0


@pytest.mark.parametrize(
    ("rows", "row_spacing", "slices", "slice_size"), [(8, 1.0, 16, 0.5), (16, 0.5, 8, 1.0)]
)
def test_fbp_parallel3d_edge_slices_of_a_long_object_keep_their_value(
    rows: int, row_spacing: float, slices: int, slice_size: float
) -> None:
    # a cylinder longer than the detector: every row sees the same disk; the edge slices' centres
    # lie inside the outermost rows' pixels, so they must come out as bright as the middle ones
    grid = VolumeGrid(shape=(slices, 32, 32), voxel_size=(slice_size, 1.0, 1.0))
    geometry = Parallel3D(
        angles=_angles(60, np.pi),
        volume=grid,
        det_rows=rows,
        det_cols=48,
        det_spacing=(row_spacing, 1.0),
    )
    flat = Parallel2D(angles=geometry.angles, volume=GRID2, det_count=48)
    sino = line_integrals([Ellipse((0.0, 0.0), (10.0, 10.0))], *ray_bundle(flat))
    data = np.repeat(sino[:, None, :], rows, axis=1).astype(np.float32)
    image = fbp(geometry, data).numpy()
    yy, xx = np.meshgrid(grid.y_centers(), grid.x_centers(), indexing="ij")
    per_slice = image[:, np.hypot(xx, yy) < 7].mean(axis=1)
    assert np.all(np.abs(per_slice - 1.0) < 0.03), per_slice


OFF_AXIS_DISKS = [
    (0.0, 0.0, 5.0, 1.0),
    (15.0, -5.0, 5.0, 0.5),
    (-10.0, 25.0, 5.0, 0.8),
    (-30.0, -10.0, 5.0, 0.3),
]


def _disk_errors(geometry, is3d: bool = False) -> np.ndarray:
    """Relative error (%) of the mean inside each disk, from strip-averaged analytic data."""
    shapes = [
        Ellipsoid(center=(x, y, 0.0), axes=(r, r, r), value=mu)
        if is3d
        else Ellipse(center=(x, y), axes=(r, r), value=mu)
        for x, y, r, mu in OFF_AXIS_DISKS
    ]
    data = np.mean(
        [line_integrals(shapes, *ray_bundle(geometry, subpixel=(s, 0.0))) for s in (-0.25, 0.25)],
        axis=0,
    )
    volume = fbp(geometry, data).numpy()
    image = volume[volume.shape[0] // 2] if is3d else volume
    grid = geometry.volume
    yy, xx = np.meshgrid(grid.y_centers(), grid.x_centers(), indexing="ij")
    return np.array(
        [
            100.0 * (image[np.hypot(xx - x, yy - y) < 0.6 * r].mean() / mu - 1.0)
            for x, y, r, mu in OFF_AXIS_DISKS
        ]
    )


@pytest.mark.parametrize("kind", ["parallel2d", "fan2d", "cone3d"])
def test_full_turn_on_an_offset_detector_half_acquisition(kind: str) -> None:
    """The axis 24 of 64 pixels off centre over 360 degrees: rays beyond the short side are
    measured once. Uniform 1/2 weights gave -7 to -33 % on the off-axis disks."""
    angles = _angles(180 if kind != "cone3d" else 90, 2 * np.pi)
    common = {"angles": angles, "center_offset": 24.0}
    if kind == "parallel2d":
        grid = VolumeGrid(shape=(80, 80), voxel_size=(1.0, 1.0))
        geometry = Parallel2D(det_count=64, det_spacing=1.5, volume=grid, **common)
    elif kind == "fan2d":
        grid = VolumeGrid(shape=(80, 80), voxel_size=(1.0, 1.0))
        geometry = Fan2D(
            det_count=64,
            det_spacing=1.5,
            source_origin=120.0,
            origin_detector=60.0,
            volume=grid,
            **common,
        )
    else:
        grid = VolumeGrid(shape=(12, 80, 80), voxel_size=(1.0, 1.0, 1.0))
        geometry = Cone3D(
            det_rows=16,
            det_cols=64,
            det_spacing=(1.5, 1.5),
            source_origin=120.0,
            origin_detector=60.0,
            volume=grid,
            **common,
        )
    errors = _disk_errors(geometry, is3d=kind == "cone3d")
    assert np.abs(errors).max() < 1.5, errors


@pytest.mark.parametrize(("start", "stop", "count"), [(0, 213, 80), (37, 250, 80), (0, 270, 90)])
def test_parallel_arcs_between_a_half_and_a_full_turn(
    start: float, stop: float, count: int
) -> None:
    """Views whose opposite direction is also in the arc share its lines; a uniform pi/range
    weight (ASTRA's) gave -15 to +15 % on some disks."""
    angles = tuple(np.deg2rad(np.linspace(start, stop, count, endpoint=False)))
    grid = VolumeGrid(shape=(80, 80), voxel_size=(1.0, 1.0))
    geometry = Parallel2D(angles=angles, det_count=96, det_spacing=1.0, volume=grid)
    errors = _disk_errors(geometry)
    assert np.abs(errors).max() < 1.5, errors
