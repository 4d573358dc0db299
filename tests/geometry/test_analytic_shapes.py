"""Analytic primitives: exact chord lengths, additivity, orientation, supersampled rasters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from algorithms.geometry import VolumeGrid
from algorithms.phantoms.analytic import (
    Ellipse,
    Ellipsoid,
    Polygon,
    contains,
    line_integrals,
    rasterize,
    tangent_distance,
)


def test_disk_chord_lengths() -> None:
    disk = Ellipse((1.0, -2.0), (5.0, 5.0), 0.0, 2.0)
    offsets = np.array([0.0, 3.0, 4.9, 6.0])
    origins = np.stack([1.0 + offsets, np.full(4, 10.0)], axis=-1)
    directions = np.tile([0.0, -3.0], (4, 1))  # not unit: lengths must still be world lengths
    expected = 2.0 * 2.0 * np.sqrt(np.clip(25.0 - offsets**2, 0, None))
    np.testing.assert_allclose(line_integrals([disk], origins, directions), expected, rtol=1e-12)


def test_rotated_ellipse_and_ellipsoid_agree_with_numeric_integration(rng) -> None:
    ellipse = Ellipse((2.0, 1.0), (6.0, 2.5), 35.0, 1.5)
    ellipsoid = Ellipsoid((1.0, -1.0, 0.5), (5.0, 3.0, 2.0), (30.0, 20.0, 10.0), 0.7)
    for shape, nd in ((ellipse, 2), (ellipsoid, 3)):
        origins = rng.uniform(-2, 2, size=(20, nd))
        directions = rng.normal(size=(20, nd))
        directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
        t = np.linspace(-15, 15, 60001)
        pts = origins[:, None, :] + t[None, :, None] * directions[:, None, :]
        numeric = contains([shape], pts).sum(axis=1) * (t[1] - t[0])
        exact = line_integrals([shape], origins, directions)
        np.testing.assert_allclose(exact, numeric, atol=2e-3)
        assert (exact > 0).mean() > 0.8  # most rays pass near the centre


def test_polygon_chord_convex_and_nonconvex() -> None:
    square = Polygon(((0.0, 0.0), (0.0, 4.0), (4.0, 4.0), (4.0, 0.0)))  # clockwise: reoriented
    assert square.area == pytest.approx(16.0)
    origins = np.array([[2.0, -5.0], [-1.0, 1.0], [0.0, 0.0]])
    directions = np.array([[0.0, 1.0], [1.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(
        line_integrals([square], origins, directions), [4.0, 4.0, 4.0 * math.sqrt(2)], atol=1e-12
    )
    # a "U": the horizontal line at y = 3 crosses both arms (1 + 1), at y = 0.5 the full base
    u_shape = Polygon(((0, 0), (3, 0), (3, 4), (2, 4), (2, 1), (1, 1), (1, 4), (0, 4)), 1.0)
    np.testing.assert_allclose(
        line_integrals([u_shape], np.array([[-1.0, 3.0], [-1.0, 0.5]]), np.array([[1.0, 0.0]] * 2)),
        [2.0, 3.0],
        atol=1e-12,
    )


def test_shapes_add_and_values_scale() -> None:
    outer = Ellipse((0.0, 0.0), (8.0, 8.0), 0.0, 1.0)
    hole = Ellipse((0.0, 0.0), (3.0, 3.0), 0.0, -1.0)
    origin = np.array([[0.0, 20.0]])
    direction = np.array([[0.0, -1.0]])
    assert line_integrals([outer, hole], origin, direction)[0] == pytest.approx(16.0 - 6.0)


def test_rasterize_orientation_and_area() -> None:
    grid = VolumeGrid(shape=(40, 60), voxel_size=(0.5, 0.5))
    # an ellipse in the upper right quadrant: y > 0 means small row indices
    image = rasterize([Ellipse((6.0, 4.0), (4.0, 2.0), 20.0, 1.0)], grid, supersample=8)
    rows, cols = np.nonzero(image > 0.5)
    assert rows.mean() == pytest.approx(19.5 - 4.0 / 0.5, abs=0.3)
    assert cols.mean() == pytest.approx(29.5 + 6.0 / 0.5, abs=0.3)
    assert image.sum() * 0.25 == pytest.approx(math.pi * 8.0, rel=2e-3)
    assert image.dtype == np.float32 and 0.0 < image[image > 0].min() < 1.0  # partial edge pixels


def test_rasterize_3d_volume_and_slice_order() -> None:
    grid = VolumeGrid(shape=(20, 16, 16), voxel_size=(1.0, 1.0, 1.0))
    blob = Ellipsoid((0.0, 0.0, 5.0), (4.0, 3.0, 2.0), (0.0, 0.0, 0.0), 2.0)
    vol = rasterize([blob], grid, supersample=4)
    assert vol.sum() == pytest.approx(2.0 * 4.0 / 3.0 * math.pi * 24.0, rel=0.01)
    z_profile = vol.sum(axis=(1, 2))
    assert int(np.argmax(z_profile)) in (14, 15)  # z = +5 is slice 9.5 + 5


def test_tangent_distance_flags_grazing_rays() -> None:
    disk = Ellipse((0.0, 0.0), (5.0, 5.0), 0.0, 1.0)
    origins = np.array([[0.0, 10.0], [4.9, 10.0], [8.0, 10.0]])
    directions = np.array([[0.0, -1.0]] * 3)
    np.testing.assert_allclose(tangent_distance([disk], origins, directions), [5.0, 0.1, 3.0])


def test_dimension_mismatch_is_an_error() -> None:
    with pytest.raises(ValueError, match="3D"):
        line_integrals([Ellipse((0, 0), (1, 1))], np.zeros((1, 3)), np.ones((1, 3)))
    with pytest.raises(ValueError, match="axes"):
        Ellipse((0, 0), (1, -1))
    with pytest.raises(ValueError, match="rotation"):
        Ellipsoid((0, 0, 0), (1, 1, 1), ((1, 0), (0, 1)))
