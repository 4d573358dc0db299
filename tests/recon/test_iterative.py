"""SIRT, SART/OS-SART and CGLS on tiny dense problems with known least-squares solutions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from algorithms.geometry import Parallel2D, VolumeGrid
from algorithms.metrics import psnr
from algorithms.operators.projector import make_projector
from algorithms.phantoms.analytic import Ellipse, line_integrals, rasterize
from algorithms.rays import ray_bundle
from algorithms.recon.cgls import cgls
from algorithms.recon.sart import sart, subset_order
from algorithms.recon.sirt import sirt


@pytest.fixture
def system(rng, dense_operator):
    """A non-negative 'projection' matrix with rows grouped as (6 angles, 8 bins) over a 4x4 image."""
    matrix = np.abs(rng.standard_normal((48, 16))) * (rng.random((48, 16)) < 0.6) + 0.01
    x_true = np.abs(rng.standard_normal(16)) + 0.1
    return dense_operator(matrix, (4, 4), (6, 8)), matrix, x_true


def _t(a: np.ndarray, shape: tuple[int, ...]) -> torch.Tensor:
    return torch.tensor(a.reshape(shape), dtype=torch.float32)


def test_sirt_converges_to_the_weighted_least_squares_solution(system, rng):
    op, m, _ = system
    y = rng.random(48) * 3  # inconsistent data
    res = sirt(op, _t(y, (6, 8)), iterations=3000, relaxation=1.8, nonneg=False)
    w = 1.0 / m.sum(axis=1)  # SIRT's fixed point solves A^T R (y - A x) = 0
    x_ref = np.linalg.lstsq(m * np.sqrt(w)[:, None], y * np.sqrt(w), rcond=None)[0]
    assert np.abs(res.image.numpy().ravel() - x_ref).max() < 2e-3 * np.abs(x_ref).max()
    residual = [r["residual"] for r in res.convergence]
    assert residual[-1] < residual[0] and all(np.isfinite(residual))


def test_sirt_nonnegativity_and_callback_stop(system):
    op, m, x_true = system
    y = m @ (x_true - 0.8)  # a truth with negative parts
    assert float(sirt(op, _t(y, (6, 8)), iterations=50).image.min()) >= 0.0
    res = sirt(op, _t(y, (6, 8)), iterations=50, callback=lambda s: s.iteration >= 4)
    assert res.stopped_early and res.iterations == 4


def test_cgls_reaches_least_squares_in_few_iterations(system, rng):
    op, m, _ = system
    y = rng.random(48) * 3
    res = cgls(op, _t(y, (6, 8)), iterations=40, tol=1e-6)
    x_ref = np.linalg.lstsq(m, y, rcond=None)[0]
    assert np.abs(res.image.numpy().ravel() - x_ref).max() < 5e-3 * np.abs(x_ref).max()
    assert res.iterations <= 40
    assert res.convergence[-1]["normal_residual"] < 1e-3 * res.convergence[0]["normal_residual"]
    stopped = cgls(op, _t(y, (6, 8)), iterations=40, callback=lambda s: s.iteration == 2)
    assert stopped.stopped_early and stopped.iterations == 2


@pytest.mark.parametrize(
    "subsets,order", [(None, "random"), (None, "golden"), (2, "random"), (3, "sequential")]
)
def test_sart_and_os_sart_recover_consistent_data(system, subsets, order):
    op, m, x_true = system
    y = _t(m @ x_true, (6, 8))
    res = sart(op, y, iterations=150, subsets=subsets, order=order, relaxation=1.0)
    assert np.abs(res.image.numpy().ravel() - x_true).max() < 0.02 * x_true.max()
    assert res.convergence[-1]["residual"] < 0.01 * res.convergence[0]["residual"]
    stopped = sart(op, y, iterations=10, subsets=subsets, order=order, callback=lambda s: True)
    assert stopped.stopped_early and stopped.iterations == 1


def test_subset_order_partitions_and_golden_spreads():
    for order in ("random", "golden", "sequential"):
        groups = subset_order(30, 6, order)
        assert sorted(np.concatenate(groups).tolist()) == list(range(30))
    golden = [int(g[0]) for g in subset_order(40, 40, "golden")]
    gaps = np.abs(np.diff(golden))
    assert np.min(np.minimum(gaps, 40 - gaps)) >= 8  # consecutive angles always far apart
    with pytest.raises(ValueError):
        subset_order(10, 11)


def test_sart_random_order_beats_sequential_after_one_sweep():
    grid = VolumeGrid(shape=(40, 40), voxel_size=(1.0, 1.0))
    shapes = [
        Ellipse(center=(0.0, 0.0), axes=(16.0, 12.0), value=1.0),
        Ellipse(center=(4.0, 2.0), axes=(5.0, 3.0), angle_deg=30.0, value=0.5),
    ]
    geometry = Parallel2D(
        angles=tuple(np.linspace(0, np.pi, 60, endpoint=False)), volume=grid, det_count=60
    )
    y = torch.tensor(line_integrals(shapes, *ray_bundle(geometry)), dtype=torch.float32)
    truth = rasterize(shapes, grid)
    op = make_projector(geometry)
    quality = {
        order: psnr(sart(op, y, iterations=1, order=order).image.numpy(), truth)
        for order in ("random", "golden", "sequential")
    }
    assert quality["random"] > quality["sequential"] + 4.0, quality
    assert quality["golden"] > quality["sequential"] + 4.0, quality


def test_tv_beats_sirt_and_fbp_on_few_noisy_angles():
    from algorithms.recon import fbp, tv

    grid = VolumeGrid(shape=(48, 48), voxel_size=(1.0, 1.0))
    shapes = [
        Ellipse(center=(0.0, 0.0), axes=(20.0, 15.0), value=1.0),
        Ellipse(center=(5.0, 3.0), axes=(6.0, 4.0), angle_deg=30.0, value=-0.5),
        Ellipse(center=(-7.0, -4.0), axes=(3.0, 3.0), value=0.5),
    ]
    geometry = Parallel2D(
        angles=tuple(np.linspace(0, np.pi, 15, endpoint=False)), volume=grid, det_count=64
    )
    clean = line_integrals(shapes, *ray_bundle(geometry))
    noise = np.random.default_rng(7).standard_normal(clean.shape)
    y = torch.tensor(
        clean + 0.02 * np.linalg.norm(clean) / np.linalg.norm(noise) * noise, dtype=torch.float32
    )
    truth = rasterize(shapes, grid)
    op = make_projector(geometry)
    lam = 1.6 * np.sqrt(15) * 0.02 * float(torch.sqrt(torch.mean(y**2)))
    q_tv = psnr(tv(op, y, lam, iterations=150).image.numpy(), truth)
    q_sirt = psnr(sirt(op, y, 100).image.numpy(), truth)
    q_fbp = psnr(fbp(geometry, y).numpy(), truth)
    assert q_tv > q_sirt + 1.0 and q_tv > q_fbp + 3.0, (q_tv, q_sirt, q_fbp)


@pytest.mark.parametrize(
    ("rows", "row_spacing", "slices", "slice_size"), [(16, 0.5, 8, 1.0), (8, 1.0, 16, 0.5)]
)
def test_sirt_edge_slices_of_an_object_longer_than_the_volume(
    rows: int, row_spacing: float, slices: int, slice_size: float
) -> None:
    """Rows between the edge slice's centre and the volume's face read that slice whole; with
    interpolation towards zero there, SIRT made the edge slices 1.195 and the next 0.93."""
    from algorithms.geometry import Parallel3D

    angles = tuple(np.linspace(0.0, np.pi, 40, endpoint=False))
    grid = VolumeGrid(shape=(slices, 24, 24), voxel_size=(slice_size, 1.0, 1.0))
    geometry = Parallel3D(
        angles=angles, volume=grid, det_rows=rows, det_cols=32, det_spacing=(row_spacing, 1.0)
    )
    flat = Parallel2D(
        angles=angles, volume=VolumeGrid(shape=(24, 24), voxel_size=(1.0, 1.0)), det_count=32
    )
    sino = line_integrals([Ellipse((0.0, 0.0), (8.0, 8.0))], *ray_bundle(flat))
    data = torch.as_tensor(np.repeat(sino[:, None, :], rows, axis=1).astype(np.float32))
    image = sirt(make_projector(geometry), data, 150).image.numpy()
    yy, xx = np.meshgrid(grid.y_centers(), grid.x_centers(), indexing="ij")
    per_slice = image[:, np.hypot(xx, yy) < 5].mean(axis=1)
    assert np.ptp(per_slice) < 0.01 and abs(float(per_slice.mean()) - 1.0) < 0.02, per_slice


def test_tv_on_a_one_pixel_grid_is_least_squares() -> None:
    """A 1 x 1 grid has no gradient: TV (and DALM's TV start) divided by its zero norm."""
    from algorithms.recon.tv import tv

    geometry = Parallel2D(
        angles=(0.0, 0.8, 1.6), volume=VolumeGrid(shape=(1, 1), voxel_size=(1.0, 1.0)), det_count=1
    )
    op = make_projector(geometry)
    data = op.forward(torch.full((1, 1), 2.0))
    image = tv(op, data, 0.1, iterations=300).image
    assert image.shape == (1, 1) and abs(float(image) - 2.0) < 0.05
