"""Labelled phantoms: labels agree with values, exact integrals agree with rasters, seeding holds."""

import numpy as np
import pytest

from algorithms.geometry import Parallel2D, VolumeGrid
from algorithms.phantoms.labelled import PhantomBuilder, disk
from algorithms.phantoms.materials import (
    MATERIAL_PHANTOMS,
    TOPOLOGY_PHANTOMS,
    foam,
    material_phantoms,
    ring,
    spiral,
)
from algorithms.phantoms.shepp_logan import (
    shepp_logan,
    shepp_logan_3d,
    shepp_logan_3d_phantom,
    shepp_logan_phantom,
)
from algorithms.rays import ray_bundle

GRID = VolumeGrid(shape=(64, 64), voxel_size=(0.5, 0.5))


def test_shepp_logan_image_levels_and_orientation() -> None:
    img = shepp_logan(64)
    assert img.shape == (64, 64) and img.dtype == np.float32
    assert img.max() == pytest.approx(1.0) and img.min() >= -1e-6
    # the small "features" at y = -0.605 are in the lower half: row index > 32 (row 0 at +y)
    rows = np.nonzero(np.isclose(img[:, 26:38], 0.3, atol=1e-3))[0]
    assert rows.max() > 48
    vol = shepp_logan_3d(24)
    assert vol.shape == (24, 24, 24) and vol.max() == pytest.approx(1.0)


@pytest.mark.parametrize(
    "make", [shepp_logan_phantom, *MATERIAL_PHANTOMS.values(), *TOPOLOGY_PHANTOMS.values()]
)
def test_labels_match_values_exactly(make) -> None:
    phantom = make().fitted_to(GRID)
    labels = phantom.labels_at_centres(GRID)
    point_values = phantom.rasterize(GRID, supersample=1)
    np.testing.assert_allclose(phantom.attenuation_image(labels), point_values, atol=1e-6)
    majority = phantom.label_map(GRID)
    assert majority.dtype == np.uint8 and majority.shape == GRID.shape
    assert np.mean(majority == labels) > 0.9


def test_material_phantoms_counts_and_presence() -> None:
    phantoms = material_phantoms()
    assert len(phantoms) == 5
    counts = {name: p.num_materials for name, p in phantoms.items()}
    assert min(counts.values()) == 2 and max(counts.values()) == 6
    grid = VolumeGrid(shape=(128, 128), voxel_size=(1.0, 1.0))
    for name, p in phantoms.items():
        labels = p.fitted_to(grid).label_map(grid)
        present = set(np.unique(labels).tolist())
        assert present == set(range(p.num_materials + 1)), name


def test_foam_is_seeded_with_many_holes() -> None:
    a, b, c = foam(seed=3), foam(seed=3), foam(seed=4)
    assert a.shapes == b.shapes and a.shapes != c.shapes
    assert len(a.shapes) - 2 >= 100


def test_ring_chord_is_exact_and_scaling_keeps_integrals() -> None:
    p = ring(outer=0.7, inner=0.45)
    o = np.array([[0.0, 5.0], [0.6, 5.0]])
    d = np.array([[0.0, -1.0], [0.0, -1.0]])
    mu = p.attenuations[1]
    expected = [2 * (0.7 - 0.45) * mu, 2 * np.sqrt(0.7**2 - 0.6**2) * mu]
    np.testing.assert_allclose(p.line_integrals(o, d), expected, rtol=1e-12)
    s = p.scaled(40.0)
    np.testing.assert_allclose(s.line_integrals(o * 40, d), expected, rtol=1e-12)
    assert s.attenuations[1] == pytest.approx(mu / 40)


def test_integrals_agree_with_fine_raster_column_sums() -> None:
    grid = VolumeGrid(shape=(128, 128), voxel_size=(0.25, 0.25))
    p = spiral().fitted_to(grid)
    # 4 rays per image column at the raster's sub-sample positions, averaged per column
    geo = Parallel2D(angles=(0.0,), det_count=512, det_spacing=0.0625, volume=grid)
    origins, directions = ray_bundle(geo)
    exact = p.line_integrals(origins, directions)[0].reshape(128, 4).mean(axis=1)
    img = p.rasterize(grid, supersample=4)
    # theta = 0 integrates along y: column sums of the raster
    approx = img.sum(axis=0) * grid.voxel_size[0]
    assert np.linalg.norm(approx - exact) / np.linalg.norm(exact) < 0.01


def test_builder_detects_a_region_outside_its_parent() -> None:
    b = PhantomBuilder("bad", {"a": 0.3, "b": 1.0})
    b.add(disk(0, 0, 0.3), "a").add(disk(0.5, 0, 0.3), "b", on="a")  # b sticks out of a
    with pytest.raises(ValueError, match="no material"):
        b.build().fitted_to(GRID).labels_at_centres(GRID)
    with pytest.raises(ValueError, match="distinct"):
        PhantomBuilder("dup", {"a": 0.5, "b": 0.5})


def test_shepp_logan_3d_labels() -> None:
    grid = VolumeGrid(shape=(24, 24, 24), voxel_size=(1.0, 1.0, 1.0))
    p = shepp_logan_3d_phantom().fitted_to(grid)
    labels = p.labels_at_centres(grid)
    np.testing.assert_allclose(
        p.attenuation_image(labels), p.rasterize(grid, supersample=1), atol=1e-6
    )
    assert {1, 2, 3} <= set(np.unique(labels).tolist())
