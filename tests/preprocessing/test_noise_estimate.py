"""The blind noise estimate recovers the relative Gaussian level of mesh projections."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.noise_estimate import noise_sigma, relative_noise_level
from algorithms.shape3d.mesh import icosphere
from algorithms.shape3d.phantoms import normalised_parallel3d
from algorithms.shape3d.raycast import raycast_mesh


def _projections() -> np.ndarray:
    geo = normalised_parallel3d(48, np.linspace(0, 180, 8, endpoint=False), units="mm")
    v, f = icosphere(1.0, 3)
    return raycast_mesh(v * np.array([0.6, 0.4, 0.5]), f, 1.0, geo, supersample=2)


@pytest.mark.parametrize("eta", [0.02, 0.1, 0.4])
def test_relative_noise_level_matches_the_added_noise(eta):
    clean = _projections()
    rng = np.random.default_rng(3)
    e = rng.standard_normal(clean.shape)
    noisy = clean + e * eta * np.linalg.norm(clean) / np.linalg.norm(e)
    assert relative_noise_level(noisy) == pytest.approx(eta, rel=0.12)


def test_clean_projections_read_as_nearly_noise_free():
    clean = _projections()
    assert relative_noise_level(clean) < 0.005


def test_sigma_is_in_data_units_and_inputs_are_checked():
    rng = np.random.default_rng(0)
    assert noise_sigma(3.0 * rng.standard_normal((4, 64, 64))) == pytest.approx(3.0, rel=0.05)
    assert relative_noise_level(np.zeros((2, 8, 8))) == 0.0
    with pytest.raises(ValueError, match="2 x 2"):
        noise_sigma(np.ones(10))
