"""Agreement with the ASTRA Toolbox (2D CPU): same sinograms, and ASTRA data reconstructs upright.

Runs when astra-toolbox is importable; with ``CI`` set in the environment a missing astra fails.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest
import torch

from algorithms.geometry import Fan2D, Parallel2D, VolumeGrid
from algorithms.operators.projector import make_projector
from algorithms.phantoms.analytic import Ellipse, Polygon, rasterize


def _astra():
    if os.environ.get("CI"):
        from algorithms import _astra

        _astra.load_astra()  # ImportError fails the test in CI
        return _astra
    pytest.importorskip("astra")
    from algorithms import _astra

    return _astra


GRID = VolumeGrid(shape=(64, 64), voxel_size=(1.0, 1.0))
# deliberately asymmetric: a triangle in the top-left, an ellipse at the right, a bar at the bottom
SHAPES = [
    Polygon(((-26.0, 12.0), (-8.0, 26.0), (-24.0, 26.0)), 1.0),
    Ellipse((14.0, 4.0), (10.0, 5.0), 30.0, 0.8),
    Polygon(((-20.0, -22.0), (10.0, -22.0), (10.0, -16.0), (-20.0, -16.0)), 0.6),
]
# smooth-edged phantom for the agreement test: on sharp polygon edges ASTRA's line kernels are
# themselves 1.5% off the exact integrals (twice our error), see docs/geometry.md
ELLIPSES = [
    Ellipse((3.0, -5.0), (20.0, 12.0), 25.0, 1.0),
    Ellipse((-6.0, 4.0), (5.0, 8.0), -10.0, 0.5),
    Ellipse((8.0, 8.0), (3.0, 3.0), 0.0, -0.4),
    Ellipse((-18.0, 16.0), (6.0, 3.0), 70.0, 0.7),
]


def _angles(count: int, stop_deg: float) -> tuple[float, ...]:
    return tuple(math.radians(stop_deg * k / count) for k in range(count))


GEOMETRIES = {
    "parallel": Parallel2D(angles=_angles(60, 180), det_count=92, volume=GRID),
    "parallel-offset": Parallel2D(
        angles=_angles(60, 180), det_count=92, center_offset=3.25, volume=GRID
    ),
    "fanflat": Fan2D(
        angles=_angles(60, 360),
        det_count=140,
        source_origin=120.0,
        origin_detector=60.0,
        volume=GRID,
    ),
    "fanflat-offset": Fan2D(
        angles=_angles(60, 360),
        det_count=140,
        source_origin=120.0,
        origin_detector=60.0,
        center_offset=-2.5,
        volume=GRID,
    ),
}
CASES = [
    ("parallel", "linear"),
    ("parallel", "strip"),
    ("parallel", "line"),
    ("parallel-offset", "linear"),
    ("parallel-offset", "strip"),
    ("fanflat", "line_fanflat"),
    ("fanflat", "strip_fanflat"),
    ("fanflat-offset", "line_fanflat"),
]


def _rel_rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.mark.parametrize("name,kind", CASES)
def test_forward_projection_agrees_with_astra(name: str, kind: str) -> None:
    astra_bridge = _astra()
    geometry = GEOMETRIES[name]
    image = rasterize(ELLIPSES, GRID, supersample=4)
    theirs = astra_bridge.forward_project(geometry, image, projector=kind)
    ours = make_projector(geometry).forward(torch.from_numpy(image)).numpy()
    assert ours.shape == theirs.shape
    assert _rel_rms(ours, theirs) <= 0.02


def test_parallel_geometry_without_our_bridge_matches() -> None:
    """Build ASTRA's geometry by hand (not through algorithms._astra) to pin the conventions."""
    _astra()
    import astra  # noqa: TID251 - tests may import astra

    geometry = GEOMETRIES["parallel"]
    image = rasterize(SHAPES, GRID, supersample=4)
    vol_geom = astra.create_vol_geom(64, 64)
    proj_geom = astra.create_proj_geom("parallel", 1.0, 92, geometry.angles_array())
    pid = astra.create_projector("linear", proj_geom, vol_geom)
    sid, theirs = astra.create_sino(image, pid)
    astra.data2d.delete(sid)
    astra.projector.delete(pid)
    ours = make_projector(geometry).forward(torch.from_numpy(image)).numpy()
    assert _rel_rms(ours, theirs) <= 1e-4  # same Joseph discretisation


def _sirt(op, sino: torch.Tensor, iterations: int) -> torch.Tensor:
    """Plain SIRT with our operator only (x <- x + C A^T R (y - A x), x >= 0)."""
    row = 1.0 / op.forward(torch.ones(op.domain_shape)).clamp_min(1e-6)
    col = 1.0 / op.adjoint(torch.ones(op.range_shape)).clamp_min(1e-6)
    x = torch.zeros(op.domain_shape)
    for _ in range(iterations):
        x = (x + col * op.adjoint(row * (sino - op.forward(x)))).clamp_min(0)
    return x


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


@pytest.mark.parametrize("name", ["parallel", "parallel-offset", "fanflat-offset"])
def test_astra_sinogram_reconstructs_upright(name: str) -> None:
    astra_bridge = _astra()
    geometry = GEOMETRIES[name]
    # data from ASTRA on a 2x finer grid (different discretisation than ours)
    fine_grid = GRID.with_shape((128, 128))
    fine = rasterize(SHAPES, fine_grid, supersample=2)
    kind = "strip" if geometry.type == "parallel2d" else "line_fanflat"
    fine_geometry = dataclasses.replace(geometry, volume=fine_grid)
    sino = astra_bridge.forward_project(fine_geometry, fine, projector=kind)
    recon = _sirt(make_projector(geometry), torch.from_numpy(sino), 60).numpy()
    truth = rasterize(SHAPES, GRID, supersample=4)
    upright = _corr(recon, truth)
    assert upright > 0.9
    for wrong in (np.flipud(truth), np.fliplr(truth), np.rot90(truth), np.rot90(truth, -1)):
        assert _corr(recon, wrong) < upright - 0.3


def test_astra_3d_calls_are_guarded_without_a_gpu() -> None:
    astra_bridge = _astra()
    if astra_bridge.cuda_available():
        pytest.skip("a CUDA GPU is present: the guard does not apply")
    from algorithms.geometry import Parallel3D

    grid = VolumeGrid(shape=(4, 8, 8), voxel_size=(1.0, 1.0, 1.0))
    geometry = Parallel3D(angles=(0.0, 1.0), det_rows=4, det_cols=8, volume=grid)
    with pytest.raises(RuntimeError, match="CUDA"):
        astra_bridge.forward_project(geometry, np.zeros(grid.shape, np.float32))
    with pytest.raises(RuntimeError, match="CUDA"):
        astra_bridge.back_project(geometry, np.zeros(geometry.data_shape, np.float32))


def test_astra_session_matches_one_shot_calls() -> None:
    astra_bridge = _astra()
    geometry = GEOMETRIES["parallel-offset"]
    image = rasterize(ELLIPSES, GRID, supersample=2)
    with astra_bridge.Session2D(geometry, "linear") as session:
        sino = session.fp(image)
        np.testing.assert_allclose(sino, astra_bridge.forward_project(geometry, image, "linear"))
        np.testing.assert_allclose(
            session.bp(sino), astra_bridge.back_project(geometry, sino, "linear"), rtol=1e-5
        )
    ours = make_projector(geometry).adjoint(torch.from_numpy(sino)).numpy()
    assert _rel_rms(ours, astra_bridge.back_project(geometry, sino, "linear")) <= 1e-4
