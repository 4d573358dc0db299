"""Simulation: exact data for every geometry, noise levels, Poisson fields, providers, fine-image path."""

import numpy as np
import pytest

from algorithms.geometry import VolumeGrid
from algorithms.phantoms.materials import ring
from algorithms.simulate import (
    PHANTOM_MODULES,
    SimulationRequest,
    add_gaussian_noise,
    available_phantoms,
    default_geometry,
    image_line_integrals,
    simulate,
    simulate_dataset,
)


@pytest.mark.parametrize("kind", ["parallel2d", "fan2d", "parallel3d", "cone3d"])
def test_every_geometry_gives_data_of_its_shape(kind: str) -> None:
    geo = default_geometry(kind, size=16, angles=8)
    sim = simulate("shepp_logan", SimulationRequest(geometry=geo))
    assert sim.clean.shape == geo.data_shape and sim.data.shape == geo.data_shape
    assert sim.volume.shape == geo.volume.shape and sim.labels.shape == geo.volume.shape
    assert sim.clean.max() > 0 and np.all(sim.clean >= -1e-6)


def test_parallel_ring_data_match_chord_lengths() -> None:
    geo = default_geometry("parallel2d", size=32, angles=4)
    sim = simulate_dataset(ring(outer=0.7, inner=0.45), geo)
    mu = sim.attenuations[1]  # per world unit on this grid (radius 16)
    u = geo.det_centers()
    r_out, r_in = 0.7 * 16, 0.45 * 16
    chord = 2 * np.sqrt(np.clip(r_out**2 - u**2, 0, None)) - 2 * np.sqrt(
        np.clip(r_in**2 - u**2, 0, None)
    )
    for row in sim.clean:  # rotationally symmetric: every angle the same
        np.testing.assert_allclose(row, mu * chord, rtol=1e-5, atol=1e-6)


def test_gaussian_noise_level_is_exact_and_seeded() -> None:
    rng = np.random.default_rng(0)
    p = rng.random((20, 30))
    noisy = add_gaussian_noise(p, 0.03, np.random.default_rng(1))
    assert np.linalg.norm(noisy - p) / np.linalg.norm(p) == pytest.approx(0.03, rel=1e-5)
    geo = default_geometry("parallel2d", size=16, angles=8)
    a = simulate("ring", SimulationRequest(geometry=geo, noise=0.02, seed=5))
    b = simulate("ring", SimulationRequest(geometry=geo, noise=0.02, seed=5))
    c = simulate("ring", SimulationRequest(geometry=geo, noise=0.02, seed=6))
    np.testing.assert_array_equal(a.data, b.data)
    assert not np.array_equal(a.data, c.data)


def test_poisson_counts_with_fields() -> None:
    geo = default_geometry("parallel2d", size=16, angles=8)
    sim = simulate("two_materials", SimulationRequest(geometry=geo, photons=1000, seed=1))
    assert sim.raw and sim.data.shape == (8, 1, 16)
    assert sim.flat.shape == (10, 1, 16) and sim.dark.shape == (10, 1, 16)
    assert abs(sim.flat.mean() - 1010) < 10 and abs(sim.dark.mean() - 10) < 1
    est = -np.log((sim.data[:, 0] - 10.0) / 1000.0)
    assert np.abs(est - sim.clean).mean() < 0.05
    with pytest.raises(ValueError, match="not both"):
        SimulationRequest(geometry=geo, photons=10, noise=0.1)


def test_providers_registry_and_unknown_name() -> None:
    assert PHANTOM_MODULES[0] == "algorithms.phantoms.library"
    mine = available_phantoms(("algorithms.phantoms.library", "algorithms.nope.phantoms"))
    assert {"shepp_logan", "foam", "five_disks", "spiral", "ring", "shepp_logan_3d"} <= set(mine)
    with pytest.raises(ValueError, match="unknown phantom"):
        simulate("no-such-phantom", SimulationRequest(geometry=default_geometry(size=8, angles=2)))


def test_2d_phantom_in_3d_geometry_is_extruded() -> None:
    geo = default_geometry("parallel3d", size=16, angles=6)
    sim = simulate("ring", SimulationRequest(geometry=geo))
    np.testing.assert_allclose(sim.clean[:, 0, :], sim.clean[:, 7, :])
    flat = simulate(
        "ring", SimulationRequest(geometry=default_geometry("parallel2d", size=16, angles=6))
    )
    np.testing.assert_allclose(sim.clean[:, 3, :], flat.clean, rtol=1e-5)


def test_fine_image_integrals_agree_with_analytic() -> None:
    geo = default_geometry("parallel2d", size=32, angles=6)
    fine = VolumeGrid(shape=(128, 128), voxel_size=(0.25, 0.25))
    phantom = ring().fitted_to(fine)
    img = phantom.rasterize(fine, supersample=4)
    approx = image_line_integrals(img, fine, geo, step=0.25)
    exact = simulate_dataset(ring(), geo).clean
    assert np.linalg.norm(approx - exact) / np.linalg.norm(exact) < 0.02


def test_mesh_phantom_truth_names_its_phantom_and_materials(tmp_path) -> None:
    import json

    import h5py

    from algorithms.io.exchange import write_simulated
    from algorithms.simulate import SimulationRequest, default_geometry, simulate

    geo = default_geometry("parallel3d", size=8, angles=4)
    _, truth = write_simulated(
        tmp_path / "c.h5", simulate("core-shell", SimulationRequest(geometry=geo))
    )
    with h5py.File(truth) as f:
        names = [n.decode() if isinstance(n, bytes) else n for n in f["materials"][()]]
        assert names == ["background", "shell", "core"]
        assert len(names) == f["attenuations"].shape[0]
        assert json.loads(f.attrs["meta"])["phantom"] == "core-shell"
