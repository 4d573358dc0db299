"""Projectors against exact analytic line integrals (no inverse crime: supersampled rasters)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from algorithms.geometry import Cone3D, Fan2D, Parallel2D, Parallel3D, VolumeGrid
from algorithms.operators.projector import make_projector
from algorithms.phantoms.analytic import (
    Ellipse,
    Ellipsoid,
    line_integrals,
    rasterize,
    tangent_distance,
)
from algorithms.rays import ray_bundle

SHAPES_2D = [
    Ellipse((3.0, -5.0), (20.0, 12.0), 25.0, 1.0),
    Ellipse((-6.0, 4.0), (5.0, 8.0), -10.0, 0.5),
    Ellipse((8.0, 8.0), (3.0, 3.0), 0.0, -0.4),
]
SHAPES_3D = [
    Ellipsoid((2.0, -3.0, 1.0), (11.0, 8.0, 6.0), (20.0, 10.0, 5.0), 1.0),
    Ellipsoid((-3.0, 3.0, -2.0), (3.0, 4.0, 5.0), (0.0, 0.0, 0.0), 0.5),
]


def _angles(count: int, stop_deg: float) -> tuple[float, ...]:
    return tuple(math.radians(stop_deg * k / count) for k in range(count))


def _relative_rms_off_edges(geometry, shapes, margin: float) -> float:
    image = rasterize(shapes, geometry.volume, supersample=4)
    origins, directions = ray_bundle(geometry)
    exact = line_integrals(shapes, origins, directions)
    ours = make_projector(geometry).forward(torch.from_numpy(image)).numpy()
    keep = tangent_distance(shapes, origins, directions) > margin
    assert keep.mean() > 0.5  # the test looks at most rays
    return float(np.linalg.norm((ours - exact)[keep]) / np.linalg.norm(exact[keep]))


GRID_2D = VolumeGrid(shape=(64, 64), voxel_size=(1.0, 1.0))
GRID_3D = VolumeGrid(shape=(32, 32, 32), voxel_size=(1.0, 1.0, 1.0))

ACCURACY_CASES = {
    "parallel2d": (Parallel2D(angles=_angles(30, 180), det_count=80, volume=GRID_2D), SHAPES_2D),
    "parallel2d-offset": (
        Parallel2D(angles=_angles(30, 180), det_count=80, center_offset=2.5, volume=GRID_2D),
        SHAPES_2D,
    ),
    "fan2d": (
        Fan2D(
            angles=_angles(30, 360),
            det_count=128,
            source_origin=100.0,
            origin_detector=60.0,
            center_offset=-1.5,
            volume=GRID_2D,
        ),
        SHAPES_2D,
    ),
    "parallel3d": (
        Parallel3D(angles=_angles(12, 180), det_rows=32, det_cols=40, volume=GRID_3D),
        SHAPES_3D,
    ),
    "cone3d": (
        Cone3D(
            angles=_angles(12, 360),
            det_rows=48,
            det_cols=64,
            source_origin=80.0,
            origin_detector=40.0,
            volume=GRID_3D,
        ),
        SHAPES_3D,
    ),
}


@pytest.mark.parametrize("case", list(ACCURACY_CASES))
def test_projector_matches_analytic_line_integrals(case: str) -> None:
    geometry, shapes = ACCURACY_CASES[case]
    assert _relative_rms_off_edges(geometry, shapes, margin=2.0) <= 0.01


def test_parallel_projection_at_zero_degrees_is_column_sums() -> None:
    grid = VolumeGrid(shape=(16, 12), voxel_size=(1.0, 1.0))
    geometry = Parallel2D(angles=(0.0, math.pi / 2), det_count=12, volume=grid)
    image = torch.from_numpy(np.random.default_rng(0).random((16, 12), dtype=np.float32))
    sino = make_projector(geometry).forward(image)
    torch.testing.assert_close(sino[0], image.sum(dim=0))  # theta = 0 integrates along y
    # theta = 90 deg: rays along +x, detector axis +y, so column 0 sees the bottom row
    rows_bottom_up = image.sum(dim=1).flip(0)  # 16 rows onto 12 detector pixels (centred)
    torch.testing.assert_close(sino[1], rows_bottom_up[2:14])


def test_center_offset_shifts_the_sinogram_towards_increasing_columns() -> None:
    grid = VolumeGrid(shape=(32, 32), voxel_size=(1.0, 1.0))
    base = Parallel2D(angles=_angles(8, 180), det_count=40, volume=grid)
    shifted = base.with_center_offset(3.0)
    image = torch.from_numpy(rasterize([Ellipse((4.0, 2.0), (6.0, 4.0), 30.0, 1.0)], grid, 4))
    a = make_projector(base).forward(image)
    b = make_projector(shifted).forward(image)
    torch.testing.assert_close(b[:, 3:], a[:, :-3], atol=1e-4, rtol=1e-4)


def test_angle_subset_equals_rows_of_the_full_projector() -> None:
    geometry, _ = ACCURACY_CASES["fan2d"]
    op = make_projector(geometry)
    idx = [3, 17, 5]
    sub = op.angle_subset(idx)  # type: ignore[attr-defined]
    x = torch.rand(op.domain_shape, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(sub.forward(x), op.forward(x)[idx])
    assert sub.geometry.num_angles == 3


def test_parallel3d_rows_interpolate_between_slices() -> None:
    grid = VolumeGrid(shape=(8, 10, 10), voxel_size=(1.0, 1.0, 1.0))
    geometry = Parallel3D(
        angles=(0.0,), det_rows=4, det_cols=10, det_spacing=(2.0, 1.0), volume=grid
    )
    vol = torch.zeros(grid.shape)
    vol[:, 5, 5] = torch.arange(8, dtype=torch.float32)  # value = slice index
    proj = make_projector(geometry).forward(vol)[0, :, 5]
    # detector rows at heights -3, -1, 1, 3 look between slices (0.5, 2.5, 4.5, 6.5)
    torch.testing.assert_close(proj, torch.tensor([0.5, 2.5, 4.5, 6.5]))


@pytest.mark.parametrize("case", ["parallel2d-offset", "fan2d", "parallel3d"])
def test_matrix_free_projector_equals_the_matrix(case: str) -> None:
    geometry, _ = ACCURACY_CASES[case]
    matrix = make_projector(geometry, method="matrix")
    free = make_projector(geometry, method="matrix-free")
    assert type(matrix) is not type(free)
    gen = torch.Generator().manual_seed(4)
    x = torch.rand(matrix.domain_shape, generator=gen)
    y = torch.rand(matrix.range_shape, generator=gen)
    torch.testing.assert_close(free.forward(x), matrix.forward(x), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(free.adjoint(y), matrix.adjoint(y), rtol=1e-4, atol=1e-4)


def test_auto_method_goes_matrix_free_for_huge_problems() -> None:
    from algorithms.operators._raydriven import RayDrivenProjector
    from algorithms.operators.projector import MATRIX_ENTRY_LIMIT, matrix_entries

    big = Parallel2D(
        angles=_angles(1500, 180),
        det_count=2048,
        volume=VolumeGrid(shape=(2048, 2048), voxel_size=(1.0, 1.0)),
    )
    assert matrix_entries(big) > MATRIX_ENTRY_LIMIT
    assert isinstance(make_projector(big), RayDrivenProjector)  # nothing is built up front
    with pytest.raises(ValueError, match="method"):
        make_projector(big, method="dense")  # type: ignore[arg-type]


@pytest.mark.cuda
@pytest.mark.parametrize("case", list(ACCURACY_CASES))
@pytest.mark.parametrize("method", ["auto", "matrix-free"])
def test_cuda_projector_matches_cpu(case: str, method: str) -> None:
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    geometry, _ = ACCURACY_CASES[case]
    cpu = make_projector(geometry, method=method)  # type: ignore[arg-type]
    gpu = make_projector(geometry, device="cuda", method=method)  # type: ignore[arg-type]
    gen = torch.Generator().manual_seed(6)
    x = torch.rand((2, *cpu.domain_shape), generator=gen)
    y = torch.rand((2, *cpu.range_shape), generator=gen)
    fx = gpu.forward(x.cuda())
    assert fx.device.type == "cuda"
    torch.testing.assert_close(fx.cpu(), cpu.forward(x), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(gpu.adjoint(y.cuda()).cpu(), cpu.adjoint(y), rtol=1e-4, atol=1e-4)
