"""Detector pixels wider than a voxel: several rays per pixel, no skipped voxels, same adjoints."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

from algorithms.geometry import Cone3D, Fan2D, Parallel2D, Parallel3D, VolumeGrid
from algorithms.metrics import psnr
from algorithms.operators._subpixels import rays_per_pixel
from algorithms.operators.projector import make_projector
from algorithms.phantoms.analytic import Ellipse, line_integrals, rasterize
from algorithms.rays import ray_bundle
from algorithms.recon.cgls import cgls


def _angles(count: int, stop_deg: float = 180.0) -> tuple[float, ...]:
    return tuple(math.radians(stop_deg * k / count) for k in range(count))


def _grid(n: int, voxel: float) -> VolumeGrid:
    return VolumeGrid(shape=(n, n), voxel_size=(voxel, voxel))


ELLIPSES = [
    Ellipse((3.0, -5.0), (20.0, 12.0), 25.0, 1.0),
    Ellipse((-6.0, 4.0), (5.0, 8.0), -10.0, 0.5),
    Ellipse((8.0, 8.0), (3.0, 3.0), 0.0, -0.4),
]


def test_rays_per_pixel_follow_the_pixel_to_voxel_ratio_at_the_axis() -> None:
    one = Parallel2D(angles=(0.0,), det_count=8, volume=_grid(8, 1.0))
    assert rays_per_pixel(one) == (1, 1)
    assert rays_per_pixel(Parallel2D(angles=(0.0,), det_count=8, volume=_grid(16, 0.5))) == (2, 1)
    assert rays_per_pixel(Parallel2D(angles=(0.0,), det_count=8, volume=_grid(8, 2.0))) == (1, 1)
    capped = Parallel2D(angles=(0.0,), det_count=8, volume=_grid(80, 0.1))
    assert rays_per_pixel(capped) == (4, 1)
    # a fan magnifies: pixels of 1.0 are 0.5 wide at the axis when the detector is as far again
    fan = Fan2D(
        angles=(0.0,), det_count=8, source_origin=50.0, origin_detector=50.0, volume=_grid(16, 0.5)
    )
    assert rays_per_pixel(fan) == (1, 1)
    tall_rows = Parallel3D(
        angles=(0.0,),
        det_rows=4,
        det_cols=8,
        det_spacing=(2.0, 1.0),
        volume=VolumeGrid(shape=(8, 8, 8), voxel_size=(1.0, 1.0, 1.0)),
    )
    assert rays_per_pixel(tall_rows) == (1, 2)


@pytest.mark.parametrize("method", ["matrix", "matrix-free"])
def test_a_fine_grid_has_no_voxel_between_rays(method: str) -> None:
    # one view, voxels half a detector pixel wide: with one ray per pixel every second column
    # of voxels would get no weight at all (the source of moire stripes in SIRT/CGLS)
    geometry = Parallel2D(angles=(0.0,), det_count=32, center_offset=0.25, volume=_grid(64, 0.5))
    sensitivity = make_projector(geometry, method=method).adjoint(torch.ones(geometry.data_shape))
    inner = sensitivity.numpy()[:, 2:-2]
    np.testing.assert_allclose(inner, inner.mean(), rtol=1e-5)


def test_a_fine_grid_matches_astra_strip_kernel() -> None:
    from algorithms import _astra as astra

    if not os.environ.get("CI") and not astra.astra_available():
        pytest.skip("astra-toolbox is not installed")  # in CI a missing astra fails below
    geometry = Parallel2D(angles=_angles(60), det_count=92, volume=_grid(128, 0.5))
    image = rasterize(ELLIPSES, geometry.volume, supersample=4)
    ours = make_projector(geometry).forward(torch.from_numpy(image)).numpy()
    strip = astra.forward_project(geometry, image, projector="strip")  # area integration
    assert np.linalg.norm(ours - strip) / np.linalg.norm(strip) < 0.002


CASES = {
    "parallel2d": Parallel2D(angles=_angles(9), det_count=24, volume=_grid(40, 0.5)),
    "fan2d": Fan2D(
        angles=_angles(9, 360),
        det_count=24,
        source_origin=60.0,
        origin_detector=20.0,
        det_spacing=1.5,
        volume=_grid(40, 0.5),
    ),
    "parallel3d": Parallel3D(
        angles=_angles(7),
        det_rows=5,
        det_cols=12,
        det_spacing=(2.0, 1.5),
        volume=VolumeGrid(shape=(10, 16, 16), voxel_size=(1.0, 0.75, 0.75)),
    ),
    "cone3d": Cone3D(
        angles=_angles(7, 360),
        det_rows=6,
        det_cols=12,
        det_spacing=(3.0, 3.0),
        source_origin=40.0,
        origin_detector=20.0,
        volume=VolumeGrid(shape=(12, 16, 16), voxel_size=(0.75, 0.75, 0.75)),
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_supersampled_projectors_are_adjoint_and_agree(name: str) -> None:
    geometry = CASES[name]
    assert max(rays_per_pixel(geometry)) > 1
    gen = torch.Generator().manual_seed(3)
    x = torch.rand(geometry.volume.shape, generator=gen, dtype=torch.float64).float()
    y = torch.rand(geometry.data_shape, generator=gen, dtype=torch.float64).float()
    methods = ["matrix-free"] if name == "cone3d" else ["matrix", "matrix-free"]
    results = []
    for method in methods:
        op = make_projector(geometry, method=method)  # type: ignore[arg-type]
        ax, aty = op.forward(x), op.adjoint(y)
        lhs, rhs = float((ax.double() * y.double()).sum()), float((x.double() * aty).sum())
        assert lhs == pytest.approx(rhs, rel=1e-5)
        results.append((ax, aty))
    if len(results) == 2:
        torch.testing.assert_close(results[0][0], results[1][0], rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(results[0][1], results[1][1], rtol=1e-4, atol=1e-4)


def test_a_pixel_is_the_mean_of_its_rays() -> None:
    # a constant-free check of the model: against exact integrals averaged over the pixel width
    geometry = Parallel2D(angles=_angles(30), det_count=92, volume=_grid(128, 0.5))
    image = rasterize(ELLIPSES, geometry.volume, supersample=4)
    ours = make_projector(geometry).forward(torch.from_numpy(image)).numpy()
    offsets = (np.arange(8) + 0.5) / 8 - 0.5
    area = np.mean(
        [line_integrals(ELLIPSES, *ray_bundle(geometry, subpixel=(f, 0.0))) for f in offsets],
        axis=0,
    )
    centre = line_integrals(ELLIPSES, *ray_bundle(geometry))
    assert np.linalg.norm(ours - area) < 0.5 * np.linalg.norm(ours - centre)


def test_cgls_on_a_grid_finer_than_the_detector_keeps_its_quality() -> None:
    """Analytic data of 64 detector pixels: CGLS on a 2x finer grid, binned 2x2, beats the native
    grid by 2.8 dB (measured; with one ray per pixel only by 0.2 dB, moire stripes eating the
    gain)."""
    angles = _angles(90)
    native = Parallel2D(angles=angles, det_count=64, center_offset=0.25, volume=_grid(64, 1.0))
    fine = Parallel2D(angles=angles, det_count=64, center_offset=0.25, volume=_grid(128, 0.5))
    data = torch.from_numpy(line_integrals(ELLIPSES, *ray_bundle(native))).float()
    truth = rasterize(ELLIPSES, native.volume, supersample=4)
    coarse = cgls(make_projector(native), data, iterations=15).image.numpy()
    detailed = cgls(make_projector(fine), data, iterations=15).image.numpy()
    binned = detailed.reshape(64, 2, 64, 2).mean(axis=(1, 3))
    assert psnr(truth, binned) >= psnr(truth, coarse) + 1.5
