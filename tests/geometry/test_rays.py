"""Rays of every geometry type: shapes, unit directions, sources, detector positions, offsets."""

from __future__ import annotations

import math

import numpy as np

from algorithms.geometry import Cone3D, Fan2D, Parallel2D, Parallel3D, VolumeGrid
from algorithms.rays import ray_bundle

GRID2 = VolumeGrid(shape=(16, 16), voxel_size=(1.0, 1.0))
GRID3 = VolumeGrid(shape=(8, 16, 16), voxel_size=(1.0, 1.0, 1.0))
ANGLES = tuple(math.radians(a) for a in (0.0, 30.0, 90.0, 200.0))


def test_parallel2d_rays() -> None:
    geometry = Parallel2D(
        angles=ANGLES, det_count=5, det_spacing=2.0, center_offset=0.5, volume=GRID2
    )
    origins, directions = ray_bundle(geometry)
    assert origins.shape == directions.shape == (4, 5, 2)
    assert origins.dtype == np.float64
    np.testing.assert_allclose(directions[0], [[0.0, -1.0]] * 5, atol=1e-15)  # theta = 0: along -y
    np.testing.assert_allclose(directions[2, 0], [1.0, 0.0], atol=1e-15)
    # theta = 0: column j passes x = u_j - axis_u; axis at column (n-1)/2 + offset = 2.5
    np.testing.assert_allclose(origins[0, :, 0], (np.arange(5) - 2.0) * 2.0 - 1.0)
    # every ray of column j passes at signed distance u_j - axis_u from the axis along e_u
    e_u = np.stack([np.cos(ANGLES), np.sin(ANGLES)], axis=-1)
    along_detector = np.einsum("adk,ak->ad", origins, e_u)
    np.testing.assert_allclose(along_detector, np.tile((np.arange(5) - 2.0) * 2.0 - 1.0, (4, 1)))
    np.testing.assert_allclose(np.einsum("adk,adk->ad", origins, directions), 0.0, atol=1e-12)


def test_fan2d_rays_start_at_the_source_and_reach_their_pixel() -> None:
    geometry = Fan2D(
        angles=ANGLES,
        det_count=7,
        source_origin=50.0,
        origin_detector=30.0,
        center_offset=-1.0,
        volume=GRID2,
    )
    origins, directions = ray_bundle(geometry)
    assert origins.shape == (4, 7, 2)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0)
    np.testing.assert_allclose(origins[0, 0], [0.0, -50.0], atol=1e-12)  # source at theta = 0
    # the ray through the rotation axis is the one of column (n-1)/2 + offset = 2
    src = origins[:, 0]
    to_axis = -src / np.linalg.norm(src, axis=-1, keepdims=True)
    np.testing.assert_allclose(directions[:, 2], to_axis, atol=1e-12)
    # all rays of an angle end on the detector line at distance origin_detector beyond the axis
    t = 80.0 / np.einsum("adk,ak->ad", directions, to_axis)
    hits = origins + t[..., None] * directions
    np.testing.assert_allclose(np.einsum("adk,ak->ad", hits, to_axis), 30.0, atol=1e-9)


def test_parallel3d_rays_are_horizontal_and_rows_are_heights() -> None:
    geometry = Parallel3D(
        angles=ANGLES, det_rows=8, det_cols=6, det_spacing=(0.5, 1.0), volume=GRID3
    )
    origins, directions = ray_bundle(geometry)
    assert origins.shape == (4, 8, 6, 3)
    np.testing.assert_allclose(directions[..., 2], 0.0)
    np.testing.assert_allclose(origins[0, :, 0, 2], (np.arange(8) - 3.5) * 0.5)  # no flip


def test_cone3d_central_ray_hits_the_axis() -> None:
    geometry = Cone3D(
        angles=ANGLES,
        det_rows=5,
        det_cols=9,
        source_origin=40.0,
        origin_detector=20.0,
        volume=GRID3,
    )
    origins, directions = ray_bundle(geometry)
    assert directions.shape == (4, 5, 9, 3)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0)
    np.testing.assert_allclose(origins[:, 0, 0, 2], 0.0)
    central = directions[:, 2, 4]
    np.testing.assert_allclose(central, -origins[:, 2, 4] / 40.0, atol=1e-12)
    # at theta = 0 row r of the centre column points at height v_r = r - 2 on the detector,
    # 60 beyond the source along +y
    np.testing.assert_allclose(
        60.0 * directions[0, :, 4, 2] / directions[0, :, 4, 1], np.arange(5) - 2.0, atol=1e-12
    )


def test_volume_intersection_gives_the_chord_through_the_box() -> None:
    from algorithms.rays import volume_intersection

    grid = VolumeGrid(shape=(10, 20), voxel_size=(1.0, 0.5))  # box x in [-5, 5], y in [-5, 5]
    origins = np.array([[0.0, 20.0], [3.0, 0.0], [7.0, 20.0], [-20.0, -20.0]])
    directions = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, -1.0], [1.0, 1.0]]) / np.array(
        [[1.0], [1.0], [1.0], [math.sqrt(2)]]
    )
    t_in, t_out = volume_intersection(origins, directions, grid)
    np.testing.assert_allclose((t_out - t_in)[[0, 1, 3]], [10.0, 10.0, 10.0 * math.sqrt(2)])
    np.testing.assert_allclose(t_in[:2], [15.0, -8.0])
    assert t_in[2] > t_out[2]  # x = 7 misses the box
    grid3 = VolumeGrid(shape=(4, 8, 8), voxel_size=(1.0, 1.0, 1.0))
    geometry = Cone3D(
        angles=(0.0,),
        det_rows=3,
        det_cols=3,
        source_origin=20.0,
        origin_detector=10.0,
        volume=grid3,
    )
    o3, d3 = ray_bundle(geometry)
    t_in3, t_out3 = volume_intersection(o3, d3, grid3)
    np.testing.assert_allclose(t_in3[0, 1, 1], 16.0)  # the central ray enters at y = -4
    np.testing.assert_allclose(t_out3[0, 1, 1], 24.0)
