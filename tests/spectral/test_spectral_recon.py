"""Joint spectral reconstruction: PDHG objective and residuals on a tiny case, joint vs channel-wise, phantom data."""

import numpy as np
import pytest
import torch

from algorithms.spectral.joint import (
    correlation_per_bin,
    default_iterations,
    make_spectral_operators,
    objective_terms,
    reconstruct_bins,
)
from algorithms.spectral.library import find_material
from algorithms.spectral.phantoms import Rod, SpectralPhantom, add_noise


def _tiny_phantom(size: int = 24) -> SpectralPhantom:
    edges = np.linspace(33.2, 132.4, 5)  # 4 bins keep the test fast
    rods = (
        Rod(find_material("Aluminum"), (size * 0.35, size * 0.4), size * 0.18),
        Rod(find_material("PTFE 2"), (size * 0.65, size * 0.62), size * 0.16),
    )
    return SpectralPhantom(rods=rods, size=size, voxel_size=1.0, edges_kev=edges)


def test_default_iterations_follow_table_1():
    assert default_iterations("linf_vtv", 7) == 550
    assert default_iterations("tnv", 12) == 600
    assert default_iterations("sirt", 40) == 100
    with pytest.raises(ValueError):
        default_iterations("nope", 7)


def test_analytic_sinograms_agree_with_the_projector_of_a_fine_raster():
    ph = _tiny_phantom(32)
    geometry = ph.geometry(5)
    projector, _ = make_spectral_operators(geometry)
    exact = ph.sinograms(geometry)
    projected = projector.forward(torch.tensor(ph.image(supersample=8))).numpy()
    # same orientation and scale: strongly correlated, small relative error
    assert np.corrcoef(exact.ravel(), projected.ravel())[0, 1] > 0.995
    assert np.abs(exact - projected).mean() < 0.03 * exact.max()


@pytest.mark.parametrize("method", ["linf_vtv", "tnv", "tv"])
def test_pdhg_objective_decreases_and_residuals_fall(method):
    ph = _tiny_phantom(16)
    geometry = ph.geometry(8)
    projector, gradient = make_spectral_operators(geometry)
    p = torch.tensor(ph.sinograms(geometry), dtype=torch.float32)
    res = reconstruct_bins(
        projector, gradient, p, method=method, lam=5.0, iterations=80, tol=0, engine="generic"
    )
    objective = [r["objective"] for r in res.convergence]
    residual = [r["residual"] for r in res.convergence]
    assert objective[-1] < 0.2 * objective[0]
    assert np.mean(objective[-10:]) <= np.mean(objective[30:40]) + 1e-6
    assert residual[-1] < 0.2 * residual[1]
    assert float(res.image.min()) >= 0.0  # non-negativity


@pytest.mark.parametrize("method", ["linf_vtv", "tnv", "tv"])
def test_fused_engine_reaches_the_generic_engines_minimum(method):
    """Same problem, both engines: objective falls, residuals fall, the minimisers agree."""
    ph = _tiny_phantom(16)
    geometry = ph.geometry(8)
    projector, gradient = make_spectral_operators(geometry)
    p = torch.tensor(ph.sinograms(geometry), dtype=torch.float32)
    kwargs = {"method": method, "lam": 5.0, "tol": 0}
    fused = reconstruct_bins(projector, gradient, p, iterations=1500, engine="fused", **kwargs)
    generic = reconstruct_bins(projector, gradient, p, iterations=1500, engine="generic", **kwargs)
    objective = [r["objective"] for r in fused.convergence]
    residual = [r["residual"] for r in fused.convergence]
    assert np.mean(objective[-10:]) < np.mean(objective[:10])
    assert residual[-1] < 0.05 * residual[1]
    assert float(fused.image.min()) >= 0.0
    a, b = fused.image.numpy(), generic.image.numpy()
    assert np.abs(a - b).max() < 0.05 * np.abs(b).max()
    # the fused records' objective is the engine's definition
    assert objective[-1] == pytest.approx(generic.convergence[-1]["objective"], rel=0.02)


@pytest.mark.slow
def test_tolerance_stops_early():
    ph = _tiny_phantom(16)
    geometry = ph.geometry(8)
    projector, gradient = make_spectral_operators(geometry)
    p = torch.tensor(ph.sinograms(geometry), dtype=torch.float32)
    res = reconstruct_bins(projector, gradient, p, lam=5.0, iterations=500, tol=3e-2)
    assert 1 < res.iterations < 500


def test_joint_regularisation_beats_sirt_on_sparse_noisy_data():
    ph = _tiny_phantom(24)
    geometry = ph.geometry(7)
    projector, gradient = make_spectral_operators(geometry)
    truth = ph.image()
    noisy = add_noise(ph.sinograms(geometry), sigma=0.05, seed=3)
    p = torch.tensor(noisy, dtype=torch.float32)
    sirt = reconstruct_bins(projector, gradient, p, method="sirt", iterations=80)
    vtv = reconstruct_bins(projector, gradient, p, method="linf_vtv", lam=1.0, iterations=100)
    cc_sirt = correlation_per_bin(sirt.image, truth).mean()
    cc_vtv = correlation_per_bin(vtv.image, truth).mean()
    assert cc_vtv > cc_sirt + 0.01
    res_norm, reg = objective_terms(projector, gradient, vtv.image, p, "linf_vtv")
    assert res_norm > 0 and reg > 0


@pytest.mark.slow
def test_linf_vtv_protects_a_very_noisy_bin_better_than_tv():
    ph = _tiny_phantom(24)
    geometry = ph.geometry(12)
    projector, gradient = make_spectral_operators(geometry)
    truth = ph.image()
    noisy = add_noise(ph.sinograms(geometry), sigma=0.02, bin_sigma={1: 1.0}, seed=5)
    p = torch.tensor(noisy, dtype=torch.float32)
    tv = reconstruct_bins(projector, gradient, p, method="tv", lam=1.0, iterations=100)
    vtv = reconstruct_bins(projector, gradient, p, method="linf_vtv", lam=1.0, iterations=100)
    assert correlation_per_bin(vtv.image, truth)[1] > correlation_per_bin(tv.image, truth)[1]


def test_bad_inputs_are_rejected():
    ph = _tiny_phantom(16)
    geometry = ph.geometry(4)
    projector, gradient = make_spectral_operators(geometry)
    p = torch.zeros((3, 4, 16))
    with pytest.raises(ValueError, match="unknown regularizer"):
        reconstruct_bins(projector, gradient, p, method="l0")
    with pytest.raises(ValueError, match="do not match"):
        reconstruct_bins(projector, gradient, torch.zeros((3, 5, 16)))
    with pytest.raises(ValueError, match="lambda"):
        reconstruct_bins(projector, gradient, p, lam=0.0)
    with pytest.raises(ValueError, match="engine"):
        reconstruct_bins(projector, gradient, p, engine="gpu")
    with pytest.raises(ValueError):
        correlation_per_bin(np.zeros((2, 3, 3)), np.zeros((2, 4, 4)))


@pytest.mark.parametrize("method", ["linf_vtv", "tnv"])
def test_the_same_scan_in_cm_reconstructs_as_in_mm(method):
    """Lengths in cm instead of mm: 10x the LACs per unit, nothing else (the regulariser used to
    act 10x harder in cm: a simulant was missed, a false 'clear')."""
    from dataclasses import replace

    from algorithms.geometry import rescaled
    from algorithms.spectral.screening import reconstruct_scan

    mm = replace(_tiny_phantom(), voxel_size=1.0, units="mm")
    geometry_mm = mm.geometry(9)
    sinograms = mm.sinograms(geometry_mm)  # line integrals: unit-free
    geometry_cm = rescaled(geometry_mm, 0.1, "cm")
    in_mm, _ = reconstruct_scan(
        sinograms, geometry_mm, method=method, lam=0.3, iterations=40, tol=0
    )
    in_cm, _ = reconstruct_scan(
        sinograms, geometry_cm, method=method, lam=0.3, iterations=40, tol=0
    )
    np.testing.assert_allclose(in_cm, 10.0 * in_mm, rtol=1e-3, atol=1e-4 * float(in_cm.max()))
