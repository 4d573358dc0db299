"""Several materials (2, 3, 4 and 6 labels): attenuations recovered within 2% on noise-free data."""

import numpy as np
import pytest

from algorithms.dalm import DALMParams, dalm
from algorithms.dalm.init import kmeans_1d
from algorithms.dalm.solver import estimate_attenuations
from algorithms.geometry import Fan2D, Parallel2D, VolumeGrid
from algorithms.metrics import dice
from algorithms.phantoms.labelled import LabelledPhantom, PhantomBuilder, disk
from algorithms.simulate import simulate_dataset


def _disks(materials: int) -> LabelledPhantom:
    """materials - 1 disks of distinct attenuations on a circle (one centred disk for two)."""
    count = materials - 1
    mats = {f"m{k}": 0.4 + 0.6 * k / max(count - 1, 1) for k in range(count)}
    b = PhantomBuilder(f"disks{materials}", mats)
    for k in range(count):
        t = np.pi / 2 + 2 * np.pi * k / count
        x, y = (0.5 * np.cos(t), 0.5 * np.sin(t)) if count > 1 else (0.0, 0.0)
        b.add(disk(float(x), float(y), 0.25 if count < 5 else 0.22), f"m{k}")
    return b.build()


def test_normal_equations_recover_known_attenuations(rng):
    per_label = rng.uniform(0, 1, (4, 10, 12))
    mu = np.array([0.0, 0.3, 0.7, 1.1])
    data = np.tensordot(mu, per_label, axes=1)
    fixed = np.array([True, False, False, False])
    np.testing.assert_allclose(
        estimate_attenuations(per_label, data, np.zeros(4), fixed), mu, atol=1e-10
    )
    # non-negative even when the unconstrained solution is not
    neg = estimate_attenuations(per_label, -data, np.zeros(4), fixed)
    assert np.all(neg >= 0)


def test_kmeans_with_known_background_finds_close_materials(rng):
    values = np.concatenate([np.zeros(2000), rng.normal(1.0, 0.02, 60), rng.normal(1.35, 0.02, 60)])
    labels, centres = kmeans_1d(values, 3, fixed_zero=True)
    np.testing.assert_allclose(centres, [0.0, 1.0, 1.35], atol=0.02)
    assert len(np.unique(labels)) == 3


@pytest.mark.parametrize("materials", [2, 3, 4, 6])
def test_attenuations_within_two_percent(materials):
    n = 128
    geometry = Parallel2D(
        angles=tuple(np.linspace(0.0, np.pi, 30, endpoint=False)),
        det_count=n,
        volume=VolumeGrid(shape=(n, n), voxel_size=(1.0, 1.0)),
    )
    sim = simulate_dataset(_disks(materials), geometry, seed=0)
    result = dalm(sim.data, geometry, DALMParams(materials=materials))
    truth = np.asarray(sim.attenuations, dtype=np.float64)
    assert result.alm.num_labels == materials
    rel = np.abs(result.alm.attenuations[1:] - truth[1:]) / truth[1:]
    assert rel.max() < 0.02, rel
    labels = result.alm.rasterize((n, n))
    for label in range(1, materials):
        assert dice(labels, sim.labels, label) > 0.95


def test_fan_beam_and_world_units():
    """Fan beam, voxel size 0.5 mm: attenuations come back per mm."""
    n = 96
    geometry = Fan2D(
        angles=tuple(np.linspace(0.0, 2 * np.pi, 30, endpoint=False)),
        det_count=140,
        det_spacing=0.5,
        source_origin=96.0,
        origin_detector=48.0,
        volume=VolumeGrid(shape=(n, n), voxel_size=(0.5, 0.5)),
    )
    sim = simulate_dataset(_disks(3), geometry, seed=0)
    result = dalm(sim.data, geometry, DALMParams(materials=3))
    per_mm = result.alm.attenuations / 0.5
    truth = np.asarray(sim.attenuations, dtype=np.float64)
    rel = np.abs(per_mm[1:] - truth[1:]) / truth[1:]
    assert rel.max() < 0.03, rel
    labels = result.alm.rasterize((n, n))
    assert min(dice(labels, sim.labels, k) for k in (1, 2)) > 0.95


@pytest.mark.parametrize("body", [0.05, 0.01])
def test_kmeans_finds_a_faint_body_beside_a_small_dense_insert(body: float) -> None:
    """20:1 and 100:1: a body below 20 % of the peak was lost (both centres on the insert)."""
    from algorithms.dalm.init import pixel_clusters

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:96, :96]
    image = np.zeros((96, 96))
    image[np.hypot(yy - 48, xx - 48) < 28] = body  # 26 % of the image
    image[np.hypot(yy - 40, xx - 55) < 7] = 1.0  # 2 %: the 99.5th percentile is the insert
    image += rng.normal(0.0, 0.02 * body, image.shape)
    labels, centres = pixel_clusters(image, 3)
    np.testing.assert_allclose(centres, [0.0, body, 1.0], rtol=0.02, atol=1e-3)
    assert np.bincount(labels.ravel(), minlength=3)[1] > 2000


def test_pixel_clusters_drop_partial_volume_halos():
    """A blurred dense disk in a light body: the edge halo between 0 and the body, and between the
    body and the disk, must not take a material's place."""
    from scipy.ndimage import gaussian_filter

    from algorithms.dalm.init import pixel_clusters

    yy, xx = np.mgrid[-1:1:96j, -1:1:96j]
    image = np.where(np.hypot(xx, yy) < 0.8, 0.4, 0.0)
    image = np.where(np.hypot(xx - 0.2, yy) < 0.3, 1.0, image)
    image = gaussian_filter(image, 1.2) + np.random.default_rng(0).normal(0, 0.01, image.shape)
    labels, centres = pixel_clusters(image, 3)
    np.testing.assert_allclose(centres, [0.0, 0.4, 1.0], atol=0.06)
    assert labels.shape == image.shape and set(np.unique(labels)) == {0, 1, 2}
    # four materials asked, three present: the missing one gets a centre in the largest gap
    labels4, centres4 = pixel_clusters(image, 4)
    assert len(centres4) == 4 and np.all(np.diff(centres4) > 0)
    assert len(np.unique(labels4)) == 3


def test_auto_init_follows_the_angular_coverage():
    from algorithms.dalm.solver import AUTO_GAP, largest_angle_gap

    def geom(lo, hi):
        return Parallel2D(
            angles=tuple(np.deg2rad(np.linspace(lo, hi, 30, endpoint=False))),
            det_count=32,
            volume=VolumeGrid(shape=(32, 32), voxel_size=(1.0, 1.0)),
        )

    assert np.isclose(largest_angle_gap(geom(0, 180)), np.deg2rad(6.0))
    assert np.isclose(largest_angle_gap(geom(-45, 45)), np.deg2rad(93.0))
    assert largest_angle_gap(geom(0, 180)) <= AUTO_GAP < largest_angle_gap(geom(-60, 60))


def test_image_tv_init_labels_the_mesh():
    """init=tv_image on a 3-material phantom: attenuations and labels close before any deformation."""
    from algorithms.dalm.init import image_tv_alm
    from algorithms.phantoms.materials import material_phantoms

    n = 96
    geometry = Parallel2D(
        angles=tuple(np.linspace(0.0, np.pi, 30, endpoint=False)),
        det_count=n,
        volume=VolumeGrid(shape=(n, n), voxel_size=(1.0, 1.0)),
    )
    sim = simulate_dataset(material_phantoms()["three_materials"], geometry, seed=0)
    alm, image = image_tv_alm(sim.data, geometry, (n, n), materials=4, edge_length=4.0)
    assert image.shape == (n, n) and alm.num_labels == 4
    truth = np.asarray(sim.attenuations, dtype=np.float64)
    np.testing.assert_allclose(alm.attenuations[1:], truth[1:], rtol=0.15)
    labels = alm.rasterize((n, n))
    assert dice(labels, sim.labels, 1) > 0.9


def _limited_angle(n: int, half_deg: float) -> Parallel2D:
    """30 parallel views over [-half_deg, half_deg) onto an n x n unit-pixel grid."""
    return Parallel2D(
        angles=tuple(np.deg2rad(np.linspace(-half_deg, half_deg, 30, endpoint=False))),
        det_count=n,
        volume=VolumeGrid(shape=(n, n), voxel_size=(1.0, 1.0)),
    )


def test_limited_angle_rule_scales_the_budget_with_the_missing_wedge():
    """gap g over 30 deg: lambda * (g/30)^2, tol / (g/30)^2 and iterations * g/30 (here 93 deg)."""
    geometry = _limited_angle(48, 45.0)
    sim = simulate_dataset(_disks(2), geometry, noise=0.0, seed=0)
    assert sim.data is not None
    kw = {"materials": 2, "init": "circle", "max_iterations": 4, "tol": 0.0}
    ruled = dalm(sim.data, geometry, DALMParams(**kw))
    plain = dalm(sim.data, geometry, DALMParams(**kw, wedge_lambda=False))
    assert len(plain.convergence) == 4
    assert len(ruled.convergence) == round(4 * 93 / 30)


def test_wedge_boost_is_full_at_256_px_and_shrinks_on_coarser_grids():
    from algorithms.dalm.solver import wedge_boost

    assert wedge_boost(3.0, (256, 256)) == pytest.approx(9.0)  # +-45 deg, as tuned
    assert wedge_boost(3.0, (512, 512)) == pytest.approx(9.0)  # not extrapolated upwards
    assert wedge_boost(3.0, (128, 128)) == pytest.approx(2.25)
    assert wedge_boost(2.0, (64, 64)) == 1.0  # never below the full-scan weight
    assert wedge_boost(1.0, (256, 256)) == 1.0


def test_limited_angle_on_a_coarse_grid_keeps_every_material():
    """64 px, +-60 deg: the full 256 px wedge boost erased both inner materials (min Dice 0)."""
    from algorithms.phantoms.materials import material_phantoms

    n = 64
    geometry = _limited_angle(n, 60.0)
    sim = simulate_dataset(material_phantoms()["three_materials"], geometry, noise=0.01, seed=3)
    assert sim.data is not None and sim.labels is not None
    result = dalm(sim.data, geometry, DALMParams(materials=4, tv_weights=(0.003,)))
    labels = result.alm.rasterize((n, n))
    assert min(dice(labels, sim.labels, k) for k in (1, 2, 3)) > 0.8


def test_multi_start_keeps_the_start_of_lowest_energy():
    """init=tv_image runs once per TV weight and keeps the lowest final energy (eq. 3); each
    start's result is the single-start run with that weight."""
    n = 64
    geometry = Parallel2D(
        angles=tuple(np.linspace(0.0, np.pi, 30, endpoint=False)),
        det_count=n,
        volume=VolumeGrid(shape=(n, n), voxel_size=(1.0, 1.0)),
    )
    from algorithms.phantoms.materials import material_phantoms

    # a foam too fine for 64 px: the two TV smoothings give different segmentations
    sim = simulate_dataset(material_phantoms()["foam"], geometry, noise=0.02, seed=0)
    weights = (0.03, 0.001)
    both = dalm(sim.data, geometry, DALMParams(materials=3, init="tv_image", tv_weights=weights))
    assert [s["tv_weight"] for s in both.starts] == list(weights)
    energies = [s["energy"] for s in both.starts]
    assert all(isinstance(e, float) for e in energies) and energies[0] != energies[1]
    chosen = int(np.argmin(energies))
    assert [s["chosen"] for s in both.starts] == [i == chosen for i in range(2)]
    single = dalm(
        sim.data, geometry, DALMParams(materials=3, init="tv_image", tv_weights=(weights[chosen],))
    )
    assert len(single.starts) == 1 and single.starts[0]["chosen"]
    np.testing.assert_array_equal(single.alm.rasterize((n, n)), both.alm.rasterize((n, n)))
    assert len(single.convergence) == both.starts[chosen]["iterations"]
    # inits without a TV weight start once
    circle = dalm(sim.data, geometry, DALMParams(materials=3, init="circle", max_iterations=3))
    assert len(circle.convergence) == 3
    assert [s["tv_weight"] for s in circle.starts] == [None]
    with pytest.raises(ValueError, match="tv_weights"):
        dalm(sim.data, geometry, DALMParams(materials=3, tv_weights=()))


def test_outputs_number_the_materials_by_attenuation():
    from algorithms.dalm.alm import ALM

    vertices = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    triangles = np.array([[0, 1, 2], [1, 3, 2]])
    alm = ALM(vertices, triangles, np.array([1, 2]), np.array([0.0, 0.9, 0.2]), (1.0, 1.0))
    ordered = alm.ordered_by_attenuation()
    np.testing.assert_allclose(ordered.attenuations, [0.0, 0.2, 0.9])
    assert ordered.labels.tolist() == [2, 1]  # each triangle keeps its material
    np.testing.assert_allclose(ordered.attenuations[ordered.labels], alm.attenuations[alm.labels])
