"""SIREN reconstruction: mid-point projector, regulariser, network, fitting and weight round trip."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from algorithms.geometry import Fan2D, Parallel2D, Parallel3D, VolumeGrid
from algorithms.inr import (
    FitSettings,
    Siren,
    SirenConfig,
    count_parameters,
    fit_siren,
    make_ray_set,
    project,
    ray_regulariser,
)
from algorithms.inr.rays import clip_rays, domain_scale
from algorithms.inr.weights import load_function, read_config, save_function
from algorithms.metrics import psnr
from algorithms.phantoms.analytic import Ellipse, line_integrals, rasterize
from algorithms.rays import ray_bundle


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny problems run faster on one thread (thread start-up costs more than the work)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _angles(n: int, stop: float = math.pi) -> tuple[float, ...]:
    return tuple(np.linspace(0.0, stop, n, endpoint=False))


def _parallel(n: int = 32, angles: int = 12, voxel: float = 1.0) -> Parallel2D:
    grid = VolumeGrid(shape=(n, n), voxel_size=(voxel, voxel))
    return Parallel2D(angles=_angles(angles), det_count=n, det_spacing=voxel, volume=grid)


@pytest.mark.parametrize(
    "geometry",
    [
        _parallel(32, 9, voxel=0.5),
        Fan2D(
            angles=_angles(7, 2 * math.pi),
            det_count=40,
            det_spacing=0.8,
            source_origin=60.0,
            origin_detector=20.0,
            volume=VolumeGrid(shape=(32, 24), voxel_size=(1.0, 1.0)),
        ),
    ],
    ids=["parallel2d", "fan2d"],
)
def test_midpoint_projection_of_gaussian_equals_its_line_integral(geometry):
    """∫ exp(-|x - c|²/σ²) dt = σ √π exp(-r²/σ²), r the distance of the line to c."""
    scale = domain_scale(geometry.volume)
    center, sigma = np.array([0.6, -0.4]) * scale / 4, 0.12 * scale

    def gaussian(points_normalised: torch.Tensor) -> torch.Tensor:
        world = points_normalised.double() * scale - torch.as_tensor(center)
        return torch.exp(-(world**2).sum(-1) / sigma**2)

    rays = make_ray_set(geometry)
    rays = type(rays)(
        *(t.double() for t in (rays.origins, rays.directions, rays.t_near, rays.t_far))
    )
    predicted, values, delta = project(gaussian, rays, 256)
    predicted_world = predicted.numpy() * scale  # normalised lengths back to world units
    origins, directions = ray_bundle(geometry)
    o, d = origins.reshape(-1, 2), directions.reshape(-1, 2)
    rel = o - center
    dist2 = (rel**2).sum(-1) - (rel * d).sum(-1) ** 2
    exact = sigma * math.sqrt(math.pi) * np.exp(-dist2 / sigma**2)
    assert values.shape == (rays.count, 256)
    assert np.max(np.abs(predicted_world - exact)) < 1e-6 * exact.max()
    assert exact.max() > 0.5 * sigma  # the test sees rays through the bump


def test_midpoint_projection_of_disk_converges_to_chord_length():
    geometry = _parallel(32, 6)
    disk = Ellipse(center=(3.0, -2.0), axes=(9.0, 9.0), value=1.0)
    scale = domain_scale(geometry.volume)

    def indicator(points: torch.Tensor) -> torch.Tensor:
        world = points.double() * scale
        return (((world[..., 0] - 3.0) ** 2 + (world[..., 1] + 2.0) ** 2) <= 81.0).double()

    rays = make_ray_set(geometry)
    rays = type(rays)(
        *(t.double() for t in (rays.origins, rays.directions, rays.t_near, rays.t_far))
    )
    exact = line_integrals([disk], *ray_bundle(geometry)).ravel()
    errors = []
    for n in (64, 1024):
        p = project(indicator, rays, n)[0].numpy() * scale
        errors.append(np.abs(p - exact).max())
    # Each chord end costs at most one interval: the error shrinks with δ = length / N.
    assert errors[1] < 2 * 32 * math.sqrt(2) / 1024 + 1e-9
    assert errors[1] < errors[0] / 4


def test_rays_that_miss_the_box_have_zero_length():
    half = np.array([1.0, 1.0])
    o = np.array([[0.0, 2.0], [0.0, 0.5], [1.5, 0.0]])
    d = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    near, far = clip_rays(o, d, half)
    np.testing.assert_allclose(far - near, [0.0, 2.0, 0.0])
    np.testing.assert_allclose(near[1], -1.0)


def test_parallel3d_rays_are_horizontal_and_cover_every_detector_pixel():
    grid = VolumeGrid(shape=(4, 16, 16), voxel_size=(1.0, 1.0, 1.0))
    geometry = Parallel3D(angles=_angles(5), det_rows=4, det_cols=16, volume=grid)
    rays = make_ray_set(geometry)
    assert rays.count == 5 * 4 * 16
    assert torch.all(rays.directions[:, 2] == 0)
    assert torch.all(rays.t_far > rays.t_near)  # every ray crosses the 16x16 square


def test_ray_regulariser_is_eq5_and_has_finite_gradient_at_zero():
    values = torch.tensor(
        [[0.0, 0.0, 1.0, 1.0, 0.25], [2.0, 2.0, 2.0, 2.0, 2.0]], requires_grad=True
    )
    delta = torch.tensor([0.04, 0.5])
    reg = ray_regulariser(values, delta, eps=1e-12)
    expected = (math.sqrt(1.0) + math.sqrt(0.75)) / math.sqrt(0.04)
    assert reg[0].item() == pytest.approx(expected, rel=1e-5)
    assert reg[1].item() == pytest.approx(0.0, abs=1e-5)  # a constant along the ray costs nothing
    reg.sum().backward()
    assert values.grad is not None and torch.all(torch.isfinite(values.grad))
    missed = ray_regulariser(values.detach(), torch.tensor([0.0, 0.0]), eps=1e-6)
    assert torch.all(missed == 0)


def test_regulariser_power_one_is_total_variation_along_the_ray():
    values = torch.tensor([[0.0, 0.2, 0.2, 1.0, 0.5]])
    delta = torch.tensor([0.1])
    tv_along = ray_regulariser(values, delta, eps=1e-12, power=1.0)
    assert tv_along.item() == pytest.approx((0.2 + 0.8 + 0.5) / 0.1, rel=1e-5)
    # the general power path agrees with eq. 5's square-root path next to p = 1/2
    near_half = ray_regulariser(values, delta, eps=1e-12, power=0.5 + 1e-7)
    assert near_half.item() == pytest.approx(ray_regulariser(values, delta, 1e-12).item(), rel=1e-4)
    # p = 2: squared differences over δ², a smoothness (H¹-like) penalty
    squared = ray_regulariser(values, delta, eps=1e-12, power=2.0)
    assert squared.item() == pytest.approx((0.04 + 0.64 + 0.25) / 0.01, rel=1e-4)
    for bad in (0.0, 2.5):
        with pytest.raises(ValueError, match="regulariser_power"):
            FitSettings(regulariser_power=bad)


@pytest.mark.parametrize("half", [(1.0, 0.5), (1.0, 1.0, 0.25)])
def test_random_regulariser_lines_are_chords_of_the_box_in_all_directions(half):
    from algorithms.inr.fit import random_lines

    lines = random_lines(
        4000, np.array(half), torch.Generator().manual_seed(3), torch.device("cpu")
    )
    assert torch.allclose(lines.directions.norm(dim=1), torch.ones(4000))
    assert torch.all(lines.t_far > lines.t_near)  # through an interior point: never a miss
    for t in (lines.t_near, lines.t_far):
        ends = lines.origins + t[:, None] * lines.directions
        assert torch.all(ends.abs() <= torch.tensor(half) + 1e-5)
        # each end lies on the box's surface
        assert torch.all(((ends.abs() - torch.tensor(half)).abs() < 1e-4).any(dim=1))
    # directions spread over the half circle / sphere, not bunched
    cos_x = lines.directions[:, 0].abs()
    assert 0.4 < float(cos_x.mean()) < 0.7


def test_regulariser_lines_enter_the_regulariser_only():
    geometry, data, _ = _disk_problem(16, 6)
    base = FitSettings(iterations=2, batch_size=32, samples=8, lam=1e-2, report_every=1)
    plain = fit_siren(geometry, data, network=SirenConfig(width=16), settings=base)
    extra = fit_siren(
        geometry,
        data,
        network=SirenConfig(width=16),
        settings=FitSettings(**(base.to_dict() | {"regulariser_lines": 64})),
    )
    # same initial network and first batch: the data term agrees, the regulariser does not
    assert extra.convergence[0]["data"] == pytest.approx(plain.convergence[0]["data"], rel=1e-6)
    assert extra.convergence[0]["regulariser"] != pytest.approx(
        plain.convergence[0]["regulariser"], rel=1e-3
    )
    with pytest.raises(ValueError, match="regulariser_lines"):
        FitSettings(regulariser_lines=-1)


def test_siren_parameter_counts_match_paper_table2():
    assert count_parameters(Siren(SirenConfig(width=32))) == 3296
    assert count_parameters(Siren(SirenConfig(width=128))) == 50048
    assert count_parameters(Siren(SirenConfig(width=512))) == 790016


def test_siren_initialisation_bounds_and_nonnegative_output():
    torch.manual_seed(0)
    model = Siren(SirenConfig(width=64, omega=30.0))
    first, hidden = model.body[0].linear.weight, model.body[1].linear.weight
    assert first.abs().max() <= 1 / 2 and first.abs().max() > 0.4  # U(-1/n, 1/n), n = 2
    bound = math.sqrt(6 / 64) / 30
    assert hidden.abs().max() <= bound and hidden.abs().max() > 0.9 * bound
    out = model(torch.rand(1000, 2) * 2 - 1)
    assert out.shape == (1000,) and torch.all(out >= 0) and torch.any(out > 0)


def _disk_problem(n: int, angles: int):
    geometry = _parallel(n, angles)
    shapes = [Ellipse(center=(1.5, -1.0), axes=(0.3 * n, 0.3 * n), value=1.0)]
    data = line_integrals(shapes, *ray_bundle(geometry))
    truth = rasterize(shapes, geometry.volume, supersample=8)
    return geometry, data, truth


def test_siren_fits_a_disk_in_a_few_hundred_iterations():
    geometry, data, truth = _disk_problem(24, 12)
    settings = FitSettings(
        iterations=150,
        lam=0.0,
        batch_size=96,
        samples=24,
        learning_rate=3e-3,
        stratified=True,
        lr_schedule="cosine",
    )
    result = fit_siren(geometry, data, network=SirenConfig(width=32), settings=settings)
    image = result.function.sample()
    assert image.shape == (24, 24) and image.dtype == np.float32
    assert psnr(image, truth) > 22.0
    losses = [r["data"] for r in result.convergence]
    assert losses[-1] < 0.05 * losses[0]


def test_callback_sees_progress_and_can_stop_the_fit():
    geometry, data, _ = _disk_problem(16, 6)
    seen: list[int] = []

    def stop_at_20(state) -> bool:
        seen.append(state.iteration)
        assert {"loss", "data", "regulariser", "residual"} <= set(state.metrics)
        return state.iteration >= 20

    settings = FitSettings(iterations=100, batch_size=32, samples=8, report_every=5)
    result = fit_siren(
        geometry, data, network=SirenConfig(width=16), settings=settings, callback=stop_at_20
    )
    assert seen == list(range(1, 21))  # every step: a cancel lands within one iteration
    assert result.iterations == 20 and result.stopped_early
    assert [r["iteration"] for r in result.convergence] == [5, 10, 15, 20]


def test_a_cancellation_between_records_stops_the_fit_at_once():
    geometry, data, _ = _disk_problem(16, 6)

    class Cancelled(Exception):
        pass

    def cancel_at_7(state) -> bool:
        if state.iteration == 7:
            raise Cancelled
        return False

    settings = FitSettings(iterations=100, batch_size=32, samples=8, report_every=50)
    with pytest.raises(Cancelled):
        fit_siren(
            geometry, data, network=SirenConfig(width=16), settings=settings, callback=cancel_at_7
        )


def test_fit_rejects_data_of_the_wrong_shape():
    geometry, data, _ = _disk_problem(16, 6)
    with pytest.raises(ValueError, match="shape"):
        fit_siren(geometry, data[:, :-1], settings=FitSettings(iterations=1))


def test_saved_weights_reproduce_the_volume_bit_for_bit(tmp_path):
    geometry, data, _ = _disk_problem(16, 6)
    settings = FitSettings(iterations=15, batch_size=32, samples=8, lam=1e-3)
    result = fit_siren(geometry, data, network=SirenConfig(width=16), settings=settings)
    path = tmp_path / "weights.safetensors"
    config = save_function(result.function, path)
    assert read_config(path) == json.loads(json.dumps(config))
    loaded = load_function(path)
    for upsample in (1, 3):
        before = result.function.sample(upsample=upsample)
        after = loaded.sample(upsample=upsample)
        assert after.shape == tuple(3 * [16, 16][i] if upsample == 3 else 16 for i in range(2))
        assert np.array_equal(before, after)
    assert np.any(before > 0)


def test_parallel3d_fits_one_3d_network_and_samples_the_volume():
    grid = VolumeGrid(shape=(4, 12, 12), voxel_size=(1.0, 1.0, 1.0))
    geometry = Parallel3D(angles=_angles(6), det_rows=4, det_cols=12, volume=grid)
    ball = [Ellipse(center=(0.0, 0.0), axes=(4.0, 4.0))]  # a cylinder along z
    o, d = ray_bundle(geometry)
    data = line_integrals(ball, o[..., :2], d[..., :2])
    settings = FitSettings(iterations=40, batch_size=64, samples=12, learning_rate=3e-3)
    result = fit_siren(geometry, data, network=SirenConfig(width=16), settings=settings)
    assert result.function.model.config.in_features == 3
    volume = result.function.sample()
    assert volume.shape == (4, 12, 12) and np.all(np.isfinite(volume))
    # the centre of the cylinder is denser than the corners after a short fit
    assert volume[:, 5:7, 5:7].mean() > volume[:, :2, :2].mean()


def test_supersampled_sample_is_the_mean_of_the_finer_grid():
    geometry, data, _ = _disk_problem(8, 4)
    result = fit_siren(
        geometry, data, network=SirenConfig(width=8), settings=FitSettings(iterations=2)
    )
    fine = result.function.sample(upsample=2)
    coarse = result.function.sample(supersample=2)
    expected = fine.reshape(8, 2, 8, 2).mean(axis=(1, 3))
    np.testing.assert_allclose(coarse, expected, rtol=1e-6, atol=1e-7)
