"""The spectral jobs end to end: spectral-calibrate writes calibration.json, spectral classifies a bag slice."""

import json

import h5py
import numpy as np
import pytest

from algorithms.geometry_schema import geometry_to_json
from algorithms.io.datasets import DatasetError
from algorithms.io.exchange import write_data_exchange
from algorithms.spectral.classify import classify_regions, segment_regions
from algorithms.spectral.library import build_library, find_material
from algorithms.spectral.materials import bin_centers
from algorithms.spectral.phantoms import SpectralPhantom, add_noise, ring_layout, rod_references
from workers.catalog import get_entry
from workers.params.spectral import SpectralCalibrateParams, SpectralParams
from workers.pipelines.context import JobContext
from workers.pipelines.spectral import run

SIZE = 40
EDGES = np.linspace(33.2, 132.4, 7)  # 6 bins keep the job small
CALIBRATION = ["Water", "PTFE", "Aluminum 2", "Graphite", "Methanol", "PMMA"]
BAG = ["Water 2", "Hyd. Peroxide"]


def _phantom(names: list[str]) -> SpectralPhantom:
    rods = ring_layout([find_material(n) for n in names], SIZE, rod_radius=4.5, ring=12.0)
    return SpectralPhantom(rods=rods, size=SIZE, voxel_size=1.0, edges_kev=EDGES)


def _write(path, phantom: SpectralPhantom, sigma: float = 0.0):
    geometry = phantom.geometry(16)
    data = add_noise(phantom.sinograms(geometry), sigma=sigma, seed=2)
    write_data_exchange(
        path,
        data.astype(np.float32),
        np.rad2deg(geometry.angles_array()),
        geometry_json=geometry_to_json(geometry),
        energies_kev=bin_centers(EDGES),
        energy_edges_kev=EDGES,
    )
    return path


@pytest.fixture(scope="module")
def calibration_file(tmp_path_factory):
    root = tmp_path_factory.mktemp("cal")
    phantom = _phantom(CALIBRATION)
    data = _write(root / "rods.h5", phantom)
    params = SpectralCalibrateParams(
        references=rod_references(phantom), iterations=120, **{"lambda": 2.0}
    )
    summary = run(JobContext(dataset_path=data, outdir=root / "out"), params)
    assert summary["materials"] == len(CALIBRATION)
    return root / "out" / "calibration.json", summary


def test_calibrate_job_writes_calibration_json(calibration_file):
    path, summary = calibration_file
    doc = json.loads(path.read_text())
    assert doc["id"] == summary["calibration_id"]
    assert len(doc["p"]) == len(doc["c"]) == 6
    assert doc["zeff_convention"] == "self-consistent"
    assert doc["zeff_exponent"] == pytest.approx(doc["n"] - 1.0)
    assert [m["name"] for m in doc["materials"]] == CALIBRATION
    assert doc["residuals"]["rho_e_mean_abs_relative"] < 0.05
    assert (path.parent / "volume.h5").exists() and (path.parent / "convergence.json").exists()


def test_spectral_job_classifies_and_alarms_on_peroxide(calibration_file, tmp_path):
    cal_path, summary = calibration_file
    data = _write(tmp_path / "bag.h5", _phantom(BAG))
    params = SpectralParams(calibration=str(cal_path), iterations=120, maps=True, **{"lambda": 2.0})
    out = tmp_path / "out"
    result = run(JobContext(dataset_path=data, outdir=out), params)
    doc = json.loads((out / "classification.json").read_text())
    assert doc["decision"] in ("alarm", "clear", "abort") and doc["reason"]
    assert doc["calibration"]["id"] == summary["calibration_id"]
    assert doc["calibration"]["zeff_exponent"] == pytest.approx(doc["calibration"]["n"] - 1)
    assert len(doc["regions"]) == 2
    names = sorted(r["match"]["material"] for r in doc["regions"])
    assert names[0].startswith("Hyd. Peroxide") and names[1].startswith("Water")
    assert doc["decision"] == "alarm" and result["alarms"] == 1
    for key in ("region", "pixels", "centroid", "lac", "rho_e", "z_eff", "match", "alarm"):
        assert key in doc["regions"][0]
    # water and peroxide lie inside the Zeff range of the references (graphite to aluminium)
    assert [r["extrapolated"] for r in doc["regions"]] == [False, False]
    for name in ("segmentation.h5", "volume.h5", "material_maps.h5", "convergence.json"):
        assert (out / name).exists()
    import h5py

    with h5py.File(out / "segmentation.h5") as f:  # the same provenance as dalm and shape3d
        assert f.attrs["algorithm"] == "spectral" and "geometry" in f.attrs
        assert json.loads(f.attrs["params"])["threshold"] == params.threshold
    # same input, same output (timings aside)
    again = run(JobContext(dataset_path=data, outdir=tmp_path / "again"), params)
    doc2 = json.loads((tmp_path / "again" / "classification.json").read_text())
    assert doc2["regions"] == doc["regions"] and again["decision"] == result["decision"]


def test_a_calibration_made_with_other_settings_aborts(calibration_file, tmp_path):
    """Its bias correction holds only for its regulariser, lambda and pixel size (a QA helper's
    1 mm calibration on a 0.5 mm bag read water as a threat and missed nitromethane)."""
    cal_path, _ = calibration_file
    assert json.loads(cal_path.read_text())["meta"]["voxel_size_mm"] == [1.0, 1.0]
    data = _write(tmp_path / "bag.h5", _phantom(BAG))
    with h5py.File(data) as f:
        geometry = json.loads(f["tomoseg/geometry"][()])
    finer = {
        **geometry,
        "volume": {**geometry["volume"], "voxel_size": [0.05, 0.05]},
        "units": "cm",
    }
    cases = [
        ({"lambda": 3.0}, None, "lambda 2, this scan uses 3"),
        ({"lambda": 2.0, "regularizer": "tnv"}, None, "regularizer 'linf_vtv'"),
        ({"lambda": 2.0}, finer, "1 x 1 mm pixels, this scan 0.5 x 0.5 mm"),
    ]
    for k, (change, geo, reason) in enumerate(cases):
        params = SpectralParams(calibration=str(cal_path), iterations=10, **change)
        out = tmp_path / f"out{k}"
        result = run(JobContext(dataset_path=data, outdir=out, geometry=geo), params)
        doc = json.loads((out / "classification.json").read_text())
        assert doc["decision"] == "abort" and reason in doc["reason"], doc["reason"]
        assert result["decision"] == "abort" and doc["regions"] == []
    # the same pixel size written in another unit is the same calibration
    same = {**geometry, "volume": {**geometry["volume"], "voxel_size": [0.1, 0.1]}, "units": "cm"}
    params = SpectralParams(calibration=str(cal_path), iterations=10, **{"lambda": 2.0})
    run(JobContext(dataset_path=data, outdir=tmp_path / "same", geometry=same), params)
    doc = json.loads((tmp_path / "same" / "classification.json").read_text())
    assert "pixel" not in doc["reason"]


def test_malformed_calibration_file_is_rejected(tmp_path):
    data = _write(tmp_path / "bag.h5", _phantom(BAG))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "tomoseg.spectral.calibration/1", "p": [1.0]}))
    garbage = tmp_path / "garbage.json"
    garbage.write_bytes(b"\x89HDF\r\n")  # e.g. a volume.h5 named as the calibration
    # Bad input (DatasetError: CLI exit 2), found before any reconstruction.
    for path, match in (
        (bad, "lacks"),
        (tmp_path / "missing.json", "not found"),
        (garbage, "not a calibration"),
    ):
        with pytest.raises(DatasetError, match=match):
            run(
                JobContext(dataset_path=data, outdir=tmp_path / "o"),
                SpectralParams(calibration=str(path)),
            )


def test_calibration_inputs_are_checked_before_the_reconstruction(tmp_path):
    phantom = _phantom(CALIBRATION)
    references = rod_references(phantom)
    with pytest.raises(ValueError, match="unknown element 'Xx'"):
        SpectralCalibrateParams(references=[{**references[0], "formula": "Xx9"}, *references[1:]])
    outside = {**references[0], "roi": {"center": [500.0, 500.0], "radius": 3.0}}
    params = SpectralCalibrateParams(references=[outside, *references[1:]])
    steps: list[str] = []
    ctx = JobContext(
        dataset_path=_write(tmp_path / "rods.h5", phantom),
        outdir=tmp_path / "o",
        progress=lambda **kw: steps.append(kw["stage"]),
    )
    with pytest.raises(DatasetError, match="lies outside the \\[40, 40\\] volume"):
        run(ctx, params)
    assert set(steps) == {"load"}  # nothing was reconstructed


def test_params_are_validated_and_catalogued():
    assert get_entry("spectral").input_kind == "spectral"
    assert get_entry("spectral-calibrate").params is SpectralCalibrateParams
    with pytest.raises(ValueError):
        SpectralParams(calibration="x", regularizer="l0")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        SpectralCalibrateParams(references=[])
    with pytest.raises(ValueError):
        SpectralParams(calibration="x", colour="red")  # type: ignore[call-arg]
    assert SpectralParams(calibration="x", **{"lambda": 5.0}).lambda_value() == 5.0


def test_decision_aborts_on_bin_mismatch_and_clears_without_threats(calibration_file):
    from algorithms.spectral.simcad import Calibration

    cal = Calibration.from_json(json.loads(calibration_file[0].read_text()))
    library, rules = build_library()
    images = np.zeros((3, 20, 20))
    _, decision = classify_regions(images, np.zeros((20, 20), int), cal, library, rules)
    assert decision["decision"] == "abort" and "bins" in decision["reason"]
    # a noise-free water disk in 1/cm on the calibration's bins: clear
    water = find_material("Water").lac(EDGES)
    yy, xx = np.mgrid[0:30, 0:30]
    disk = (yy - 15) ** 2 + (xx - 15) ** 2 <= 64
    images = water[:, None, None] * disk[None]
    labels = segment_regions(images)
    regions, decision = classify_regions(images, labels, cal, library, rules)
    assert len(regions) == 1 and regions[0]["match"]["material"].startswith("Water")
    assert decision["decision"] == "clear"


def test_segmentation_keeps_light_objects_beside_metal():
    yy, xx = np.mgrid[0:40, 0:40]
    mean = np.zeros((40, 40))
    mean[(yy - 10) ** 2 + (xx - 10) ** 2 <= 25] = 1.2  # aluminium-like
    mean[(yy - 28) ** 2 + (xx - 28) ** 2 <= 25] = 0.12  # silicon powder / light liquid
    mean[2, 35] = 0.5  # a single-pixel streak is not an object
    labels = segment_regions(np.stack([mean, mean]))
    assert labels.max() == 2 and labels[10, 10] != labels[28, 28] and labels[2, 35] == 0
    with pytest.raises(ValueError, match="threshold"):
        segment_regions(np.stack([mean]), threshold=0.0)


def test_a_calibration_edited_after_it_was_made_is_refused(calibration_file, tmp_path):
    path, _ = calibration_file
    doc = json.loads(path.read_text())
    doc["p"][0] *= 1.01
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps(doc))
    data = _write(tmp_path / "bag.h5", _phantom(BAG))
    with pytest.raises(DatasetError, match="changed after it was made"):
        run(
            JobContext(dataset_path=data, outdir=tmp_path / "o"),
            SpectralParams(calibration=str(edited)),
        )


def test_bag_truth_labels_its_container_wall() -> None:
    """The truth file's labels, image and materials agree: the PMMA wall is a region too."""
    from algorithms.simulate import SimulationRequest, default_geometry, simulate

    sim = simulate("spectral-bag", SimulationRequest(geometry=default_geometry(size=64, angles=8)))
    assert sim.labels is not None and sim.volume is not None and sim.materials is not None
    wall = sim.materials.index("PMMA")
    assert wall == int(sim.labels.max())
    mean = sim.volume.mean(axis=0)
    # every pixel wholly inside some material (away from the partial-area rims) is labelled
    covered = mean > 0.5 * float(mean[sim.labels == wall].max())
    interior = covered & (np.abs(np.gradient(mean)[0]) + np.abs(np.gradient(mean)[1]) < 1e-9)
    assert interior.any() and np.all(sim.labels[interior] > 0)
    np.testing.assert_allclose(
        sim.attenuations[wall], sim.volume[:, sim.labels == wall].max(axis=1), rtol=1e-5
    )


def test_references_that_cannot_be_read_back_are_refused(tmp_path):
    """Swapped ROIs gave a 'succeeded' calibration with negative rho_e and NaN Zeff (then every
    screening job called it tampered with); duplicates fitted nonsense without a word."""
    phantom = _phantom(CALIBRATION)
    references = rod_references(phantom)
    with pytest.raises(ValueError, match="is also reference 0"):
        SpectralCalibrateParams(references=[references[0], *references])
    same_roi = {**references[1], "roi": references[0]["roi"]}
    with pytest.raises(ValueError, match="the same ROI as reference"):
        SpectralCalibrateParams(references=[references[0], same_roi, *references[2:]])
    swapped = [
        {**references[0], "roi": references[1]["roi"]},
        {**references[1], "roi": references[0]["roi"]},
        *references[2:],
    ]
    params = SpectralCalibrateParams(references=swapped, iterations=60, **{"lambda": 2.0})
    ctx = JobContext(dataset_path=_write(tmp_path / "rods.h5", phantom), outdir=tmp_path / "o")
    with pytest.raises(DatasetError, match="its ROI or its material is probably wrong"):
        run(ctx, params)


def test_rules_must_name_known_materials_and_categories():
    with pytest.raises(ValueError, match=r"rules.boxes.0.materials: unknown material"):
        SpectralParams(calibration="c", rules={"boxes": [{"materials": ["Hyd. Peroxyde"]}]})
    with pytest.raises(ValueError, match="unknown categories \\['thret'\\]"):
        SpectralParams(calibration="c", rules={"threat_categories": ["thret"]})
    custom = [{"name": "Gel X", "formula": "H2O", "density": 1.1, "category": "threat"}]
    SpectralParams(  # a material the job itself adds is known
        calibration="c", materials=custom, rules={"boxes": [{"materials": ["Gel X"]}]}
    )


def test_regions_at_the_field_of_view_edge_or_unmatched_are_warned_about():
    """A clear decision used to hide a threat read 16 % off at the edge of the field of view,
    and a rod merged with its container (matching nothing)."""
    from algorithms.spectral.classify import _region_warnings

    labels = np.zeros((40, 40), dtype=np.int32)
    labels[18:22, 18:22] = 1  # in the middle
    labels[18:22, 36:40] = 2  # at the edge of the inscribed circle

    def entry(k, within, alarm=False):
        match = {
            "material": "PMMA",
            "category": "benign",
            "distance": 0.07,
            "within_tolerance": within,
        }
        return {"region": k, "alarm": alarm, "match": match}

    notes = _region_warnings([entry(1, False), entry(2, True)], labels, 0.05)
    assert any("region 2 reaches the edge of the field of view" in n for n in notes)
    assert any("region 1 matches no library material (nearest PMMA" in n for n in notes)
    assert len(notes) == 2


def test_a_box_for_another_zeff_convention_is_named_not_silently_skipped(
    calibration_file, tmp_path
):
    cal_path, _ = calibration_file
    data = _write(tmp_path / "bag.h5", _phantom(BAG))
    box = {"name": "paper table", "rho_e": [0.5, 0.6], "z_eff": [7.0, 8.0], "zeff_exponent": 8.0}
    params = SpectralParams(
        calibration=str(cal_path), iterations=60, rules={"boxes": [box]}, **{"lambda": 2.0}
    )
    summary = run(JobContext(dataset_path=data, outdir=tmp_path / "o"), params)
    assert any("'paper table' is drawn for Zeff exponent 8.0" in w for w in summary["warnings"])
