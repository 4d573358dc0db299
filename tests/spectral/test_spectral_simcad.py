"""SIMCAD: rho_e/Zeff from formulas, calibration recovering known p, c, n, estimation, malformed inputs."""

import json

import numpy as np
import pytest

from algorithms.spectral.library import CALIBRATION_MATERIALS, build_library, find_material
from algorithms.spectral.materials import (
    PAPER_BIN_EDGES_KEV,
    bin_centers,
    effective_atomic_number,
    electron_density,
    parse_formula,
)
from algorithms.spectral.simcad import Calibration, Reference, calibrate, estimate

EDGES = PAPER_BIN_EDGES_KEV
CENTERS = bin_centers(EDGES)


def test_formula_parsing_and_paper_table_values():
    assert parse_formula("(CO3C13H8)n") == {"C": 14.0, "O": 3.0, "H": 8.0}
    assert parse_formula("CH3NO2") == {"C": 1.0, "H": 3.0, "N": 1.0, "O": 2.0}
    # Table 2/3 values (l = 8) are reproduced from composition and density
    assert electron_density("H2O", 0.997) == pytest.approx(0.554, abs=0.002)
    assert effective_atomic_number("H2O", 8.0) == pytest.approx(7.78, abs=0.01)
    assert effective_atomic_number("(C2F4)n", 8.0) == pytest.approx(8.70, abs=0.01)
    assert effective_atomic_number("(C5O2H8)n", 8.0) == pytest.approx(7.02, abs=0.01)
    # the classic exponent 2.94 gives the textbook 7.42 for water
    assert effective_atomic_number("H2O", 2.94) == pytest.approx(7.42, abs=0.02)


@pytest.mark.parametrize("bad", ["Xy2", "C2H(", "H2O)", "", "0*H2O"])
def test_bad_formulas_are_rejected(bad):
    with pytest.raises(ValueError):
        electron_density(bad, 1.0)


def test_calibration_recovers_known_p_c_n(rng):
    n_true = 4.1
    p_true = np.linspace(0.9, 0.05, 15) * 1e-3
    c_true = np.linspace(0.40, 0.28, 15)
    refs = []
    for m in CALIBRATION_MATERIALS:
        rho = electron_density(m["composition"], m["density"])
        z = effective_atomic_number(m["composition"], 8.0)
        lac = rho * (z ** (n_true - 1) * p_true + c_true)
        refs.append(Reference(m["name"], m["composition"], m["density"], lac))
    cal = calibrate(refs, CENTERS, zeff_exponent=8.0)
    assert cal.n == pytest.approx(n_true, abs=2e-3)
    np.testing.assert_allclose(cal.p, p_true, rtol=1e-2)
    np.testing.assert_allclose(cal.c, c_true, rtol=1e-3)
    assert cal.residuals["lac_rms_relative"] < 1e-4


@pytest.fixture(scope="module")
def xraydb_calibration() -> Calibration:
    refs = []
    for m in CALIBRATION_MATERIALS:
        mat = find_material(m["name"])
        refs.append(Reference(mat.name, mat.composition, mat.density, mat.lac(EDGES)))
    return calibrate(refs, CENTERS, energy_edges_kev=EDGES)


@pytest.mark.parametrize("name", ["Water 2", "Aluminum", "PTFE 2"])
def test_estimation_recovers_materials_from_noise_free_lacs(name, xraydb_calibration):
    cal = xraydb_calibration
    mat = find_material(name)
    est = estimate(cal, mat.lac(EDGES))
    assert est.rho_e == pytest.approx(mat.rho_e(), rel=0.01)
    assert est.z_eff == pytest.approx(mat.z_eff(cal.zeff_exponent), rel=0.01)
    assert est.valid


def test_self_consistent_convention_beats_l8_model_floor(xraydb_calibration):
    refs = [
        Reference(m["name"], m["composition"], m["density"], find_material(m["name"]).lac(EDGES))
        for m in CALIBRATION_MATERIALS
    ]
    fixed = calibrate(refs, CENTERS, zeff_exponent=8.0)
    sc = xraydb_calibration
    assert sc.zeff_convention == "self-consistent"
    assert sc.zeff_exponent == pytest.approx(sc.n - 1.0)
    assert sc.residuals["z_eff_mean_abs_relative"] < 0.003
    assert fixed.residuals["z_eff_mean_abs_relative"] > 3 * sc.residuals["z_eff_mean_abs_relative"]


def test_estimate_uncertainty_grows_with_noise(xraydb_calibration, rng):
    lac = find_material("Water 2").lac(EDGES)
    small = estimate(xraydb_calibration, lac, lac_sem=np.full(15, 1e-4))
    large = estimate(xraydb_calibration, lac, lac_sem=np.full(15, 1e-2))
    assert large.z_eff_std > 10 * small.z_eff_std > 0
    assert large.rho_e_std > 10 * small.rho_e_std > 0


def test_calibration_json_round_trip(xraydb_calibration):
    doc = json.loads(json.dumps(xraydb_calibration.to_json()))
    again = Calibration.from_json(doc)
    np.testing.assert_allclose(again.p, xraydb_calibration.p)
    assert again.n == pytest.approx(xraydb_calibration.n)
    assert doc["id"].startswith("cal-") and doc["id"] == again.id


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("p"), "lacks 'p'"),
        (lambda d: d.update(format="other"), "not a spectral calibration"),
        (lambda d: d.update(c=d["c"][:-1]), "equal-length"),
        (lambda d: d.update(n=99.0), "outside"),
        (lambda d: d.update(p=["a"] * 15), "non-numeric"),
        (lambda d: d.update(zeff_exponent=-1), "positive"),
        (lambda d: d.update(p=[float("nan")] * 15), "NaN"),
    ],
)
def test_malformed_calibrations_are_rejected(xraydb_calibration, mutate, message):
    doc = json.loads(json.dumps(xraydb_calibration.to_json()))
    mutate(doc)
    with pytest.raises(ValueError, match=message):
        Calibration.from_json(doc)
    with pytest.raises(ValueError):
        Calibration.from_json([1, 2, 3])


def test_calibration_needs_enough_distinct_references():
    water = find_material("Water")
    refs = [Reference(f"w{k}", "H2O", 0.997, water.lac(EDGES)) for k in range(4)]
    with pytest.raises(ValueError, match="two different Zeff"):
        calibrate(refs, CENTERS)
    with pytest.raises(ValueError, match="at least three"):
        calibrate(refs[:2], CENTERS)
    with pytest.raises(ValueError, match="bins"):
        estimate_lac = np.ones(3)
        refs2 = [
            Reference(m.name, m.composition, m.density, m.lac(EDGES))
            for m in map(find_material, ["Water", "PTFE", "Silicon"])
        ]
        estimate(calibrate(refs2, CENTERS), estimate_lac)


def test_unknown_materials_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="unknown material 'Kryptonite'"):
        find_material("Kryptonite")
    with pytest.raises(ValueError, match="unknown element"):
        build_library([{"name": "X", "formula": "Qq2", "density": 1.0}])
    with pytest.raises(ValueError, match="lacks 'density'"):
        build_library([{"name": "X", "formula": "H2O"}])
    with pytest.raises(ValueError, match="unknown fields"):
        build_library([{"name": "X", "formula": "H2O", "density": 1.0, "colour": "red"}])
    bad = tmp_path / "lib.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="cannot read material library"):
        build_library(path=bad)
    good = tmp_path / "good.json"
    good.write_text(
        json.dumps(
            {
                "materials": [
                    {"name": "TATP sim", "formula": "C9H18O6", "density": 1.2, "category": "threat"}
                ]
            }
        )
    )
    lib, _ = build_library(path=good)
    assert find_material("TATP sim", lib).threat


def test_region_refit_recovers_lacs_a_biased_reconstruction_lost():
    """Data-consistent refit: shrunken, streaky region values, exact data -> the true LACs."""
    import torch

    from algorithms.spectral.classify import refit_region_lacs, segment_regions
    from algorithms.spectral.joint import make_spectral_operators
    from algorithms.spectral.phantoms import Rod, SpectralPhantom

    edges = np.linspace(33.2, 132.4, 4)
    rods = (
        Rod(find_material("Aluminum"), (10.0, 10.5), 5.0),
        Rod(find_material("Water"), (22.0, 21.5), 4.5),
    )
    ph = SpectralPhantom(rods=rods, size=32, voxel_size=1.0, edges_kev=edges)
    geometry = ph.geometry(9)
    projector, _ = make_spectral_operators(geometry)
    truth = ph.image(supersample=8)  # per mm, partial volume at the edges
    data = ph.sinograms(geometry)
    # a "regularised" image: contrast shrunk by 15 %, edges blurred
    from scipy import ndimage

    biased = np.stack([ndimage.gaussian_filter(0.85 * b, 0.8) for b in truth])
    labels = segment_regions(biased * 10.0, 0.05, 5)
    assert labels.max() == 2

    def forward(x):
        return projector.forward(torch.from_numpy(np.ascontiguousarray(x))).numpy()

    lac, sem = refit_region_lacs(biased, labels, forward, data)
    for rod in rods:
        want = rod.material.lac(edges) / 10.0  # per mm
        got = lac[int(labels[int(rod.center[0]), int(rod.center[1])]) - 1]
        np.testing.assert_allclose(got, want, rtol=0.03)
    assert np.all(sem >= 0)


def test_calibration_warns_when_n_sits_at_its_search_bound() -> None:
    import numpy as np

    from algorithms.spectral.simcad import _calibration_warnings

    z = np.array([6.0, 7.4, 8.3])
    at_edge = _calibration_warnings(2.52, True, z)
    assert any("edge of its search range" in w for w in at_edge)
    typical = _calibration_warnings(4.2, True, z)
    assert not any("edge" in w for w in typical)
    assert any("Zeff 6.00-8.30" in w for w in typical)
    assert not any("edge" in w for w in _calibration_warnings(2.5, False, z))  # n given, not fitted


def test_a_reference_with_a_wrong_density_is_refused_even_when_the_fit_absorbs_it():
    """Three references, PTFE given at half its density: n runs to the edge of its range and
    no single reference reads back 25 % off, but together they read back about 9 % off (sound
    ones: under 1 %), so the calibration is refused; the same references, right, are fine."""
    rng = np.random.default_rng(3)

    def references(ptfe_density_factor: float) -> list[Reference]:
        out = []
        for name in ("Graphite", "PTFE", "Water"):
            mat = find_material(name)
            lac = mat.lac(EDGES) * (1 + 0.02 * rng.standard_normal(len(CENTERS)))
            factor = ptfe_density_factor if name == "PTFE" else 1.0
            out.append(Reference(mat.name, mat.composition, mat.density * factor, lac))
        return out

    with pytest.raises(ValueError, match="disagree with one another"):
        calibrate(references(1.1 / 2.16), CENTERS, energy_edges_kev=EDGES)
    sound = calibrate(references(1.0), CENTERS, energy_edges_kev=EDGES)
    assert sound.residuals["rho_e_mean_abs_relative"] < 0.01
