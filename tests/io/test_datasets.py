"""Dataset readers: formats, geometry precedence, flat/dark, slabs, auto centre, and every error."""

import json
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

from algorithms.geometry_schema import geometry_to_json
from algorithms.io.datasets import DatasetError, inspect_dataset, load_dataset
from algorithms.io.exchange import (
    write_data_exchange,
    write_npy_with_geometry,
    write_nxtomo,
)
from algorithms.simulate import SimulationRequest, default_geometry, simulate

THETA = np.linspace(0.0, 180.0, 12, endpoint=False)


def _sino(rng: np.random.Generator, rows: int = 1, cols: int = 16) -> np.ndarray:
    return rng.random((len(THETA), rows, cols)).astype(np.float32)


def test_exchange_default_geometry_2d_and_3d(tmp_path: Path, rng: np.random.Generator) -> None:
    write_data_exchange(tmp_path / "a.h5", _sino(rng), THETA)
    ds = load_dataset(tmp_path / "a.h5")
    assert ds.geometry.type == "parallel2d" and ds.data.shape == (12, 16)
    assert ds.meta["geometry_source"] == "default"
    np.testing.assert_allclose(np.rad2deg(ds.geometry.angles_array()), THETA)
    write_data_exchange(tmp_path / "b.h5", _sino(rng, rows=4), THETA)
    ds3 = load_dataset(tmp_path / "b.h5")
    assert ds3.geometry.type == "parallel3d" and ds3.data.shape == (12, 4, 16)


def test_geometry_precedence_request_over_file(tmp_path: Path, rng: np.random.Generator) -> None:
    geo = default_geometry("parallel2d", size=16, angles=12)
    file_json = geometry_to_json(geo.with_center_offset(1.0))
    write_data_exchange(tmp_path / "a.h5", _sino(rng), THETA, geometry_json=file_json)
    assert load_dataset(tmp_path / "a.h5").geometry.center_offset == 1.0
    request = geometry_to_json(geo.with_center_offset(-2.0))
    ds = load_dataset(tmp_path / "a.h5", geometry=request)
    assert ds.geometry.center_offset == -2.0 and ds.meta["geometry_source"] == "request"
    assert inspect_dataset(tmp_path / "a.h5")["geometry"]["center_offset"] == 1.0


def test_flat_dark_log_and_nxtomo_image_keys(tmp_path: Path) -> None:
    geo = default_geometry("parallel2d", size=24, angles=12)
    sim = simulate("ring", SimulationRequest(geometry=geo, photons=2e4, seed=2))
    assert sim.raw and sim.data.dtype == np.uint16
    write_data_exchange(
        tmp_path / "raw.h5", sim.data, THETA, geometry_to_json(geo), sim.flat, sim.dark
    )
    ds = load_dataset(tmp_path / "raw.h5")
    assert ds.meta["preprocessed"]
    assert np.abs(ds.data - sim.clean).max() < 0.05
    # NXtomo with flats, darks and an invalid (3) frame that must be ignored
    write_nxtomo(tmp_path / "scan.nxs", sim.data, THETA, flats=sim.flat, darks=sim.dark)
    with h5py.File(tmp_path / "scan.nxs", "a") as f:
        keys = f["entry/instrument/detector/image_key"]
        k = keys[()]
        k[-1] = 3
        keys[...] = k
    nx = load_dataset(
        tmp_path / "scan.nxs", geometry=geometry_to_json(geo.with_angles(geo.angles[:-1]))
    )
    assert nx.meta["format"] == "nxtomo" and nx.data.shape == (11, 24)
    np.testing.assert_allclose(nx.data, ds.data[:11], atol=1e-5)
    info = inspect_dataset(
        tmp_path / "scan.nxs", geometry=geometry_to_json(geo.with_angles(geo.angles[:-1]))
    )
    assert info["format"] == "nxtomo" and info["raw"]


def test_several_nxtomo_entries_read_the_first_and_say_so(tmp_path: Path) -> None:
    geo = default_geometry("parallel2d", size=24, angles=12)
    sim = simulate("ring", SimulationRequest(geometry=geo, photons=2e4, seed=2))
    write_nxtomo(tmp_path / "two.nxs", sim.data, THETA, flats=sim.flat, darks=sim.dark)
    with h5py.File(tmp_path / "two.nxs", "a") as f:
        f.copy("entry", "entry_b")
    ds = load_dataset(tmp_path / "two.nxs")
    assert ds.meta["format"] == "nxtomo"
    (note,) = [w for w in ds.meta["warnings"] if "NXtomo entries" in w]
    assert "only /entry is read" in note and "/entry_b" in note
    write_nxtomo(tmp_path / "one.nxs", sim.data, THETA, flats=sim.flat, darks=sim.dark)
    assert not any(
        "NXtomo entries" in w for w in load_dataset(tmp_path / "one.nxs").meta["warnings"]
    )


def test_nxtomo_paths_can_be_overridden(tmp_path: Path, rng: np.random.Generator) -> None:
    with h5py.File(tmp_path / "odd.h5", "w") as f:
        f["scan/frames"] = _sino(rng, rows=2)
        f["scan/angles"] = THETA
        f["scan/keys"] = np.zeros(len(THETA), dtype=int)
    paths = {"data": "/scan/frames", "rotation_angle": "/scan/angles", "image_key": "/scan/keys"}
    ds = load_dataset(tmp_path / "odd.h5", nxtomo_paths=paths)
    assert ds.data.shape == (12, 2, 16)


def test_spectral_and_npy(tmp_path: Path, rng: np.random.Generator) -> None:
    data = rng.random((3, 12, 1, 16)).astype(np.float32)
    write_data_exchange(tmp_path / "s.h5", data, THETA, energies_kev=[40.0, 60.0, 80.0])
    ds = load_dataset(tmp_path / "s.h5")
    assert ds.kind == "spectral" and ds.data.shape == (3, 12, 16)
    np.testing.assert_array_equal(ds.energies_kev, [40.0, 60.0, 80.0])
    geo = default_geometry("parallel2d", size=16, angles=12)
    write_npy_with_geometry(tmp_path / "x.npy", data[0, :, 0, :], geometry_to_json(geo))
    npy = load_dataset(tmp_path / "x.npy")
    assert npy.meta["format"] == "npy" and npy.data.shape == (12, 16)
    assert inspect_dataset(tmp_path / "x.npy")["shape"] == [12, 16]


def test_rows_slab_reads_only_those_rows(tmp_path: Path, rng: np.random.Generator) -> None:
    geo = default_geometry("parallel3d", size=16, angles=12)
    data = _sino(rng, rows=16)
    write_data_exchange(tmp_path / "v.h5", data, THETA, geometry_to_json(geo))
    ds = load_dataset(tmp_path / "v.h5", rows=(4, 9))
    np.testing.assert_array_equal(ds.data, data[:, 4:9, :])
    assert ds.geometry.det_rows == 5 and ds.geometry.volume.shape == (5, 16, 16)
    with pytest.raises(DatasetError, match="slab"):
        load_dataset(tmp_path / "v.h5", rows=(10, 30))
    data[:, :2] *= np.float32(1e-12)  # faint rows of a normal scan: a slab of them still loads
    write_data_exchange(tmp_path / "f.h5", data, THETA, geometry_to_json(geo))
    assert load_dataset(tmp_path / "f.h5", rows=(0, 2)).data.max() < 1e-11


def test_auto_center_offset_is_estimated_and_recorded(tmp_path: Path) -> None:
    geo = default_geometry("parallel2d", size=48, angles=90).with_center_offset(2.5)
    sim = simulate("three_materials", SimulationRequest(geometry=geo))
    auto = geometry_to_json(geo)
    auto["center_offset"] = "auto"
    write_data_exchange(tmp_path / "c.h5", sim.data, np.rad2deg(geo.angles_array()), auto)
    ds = load_dataset(tmp_path / "c.h5")
    assert abs(ds.meta["center_offset_used"] - 2.5) < 0.5
    assert (
        ds.meta["center_offset_estimated"]
        and ds.geometry_json["center_offset"] == ds.geometry.center_offset
    )


@pytest.mark.parametrize(
    ("angles", "scale", "reason"),
    [
        ([30.0] * 3, 1.0, "at 1 angle"),  # repeats of one view gave a confident 0.4 px
        ([10.0] * 3 + [100.0] * 3, 1.0, "at 2 angle"),
        (list(THETA), 0.0, "no signal"),  # all-zero data gave -7.5 px
        ([0.0, 180.0], 1.0, None),  # two opposite views fix the axis exactly
    ],
)
def test_auto_centre_refuses_views_that_cannot_fix_the_axis(
    tmp_path: Path, angles: list[float], scale: float, reason: str | None
) -> None:
    geo = default_geometry("parallel2d", size=32, angles=4).with_angles(tuple(np.deg2rad(angles)))
    sim = simulate("three_materials", SimulationRequest(geometry=geo))
    auto = geometry_to_json(geo) | {"center_offset": "auto"}
    write_data_exchange(tmp_path / "c.h5", sim.data * scale, np.asarray(angles), auto)
    if reason is None:
        assert abs(load_dataset(tmp_path / "c.h5").meta["center_offset_used"]) < 0.05
        return
    with pytest.raises(DatasetError, match=reason):
        load_dataset(tmp_path / "c.h5")


# ------------------------------------------------------------------ errors, one test each
def test_error_not_hdf5(tmp_path: Path) -> None:
    (tmp_path / "x.h5").write_text("hello")
    with pytest.raises(DatasetError, match="not an HDF5"):
        load_dataset(tmp_path / "x.h5")


def test_error_truncated_file(tmp_path: Path, rng: np.random.Generator) -> None:
    write_data_exchange(tmp_path / "a.h5", rng.random((12, 64, 64)).astype(np.float32), THETA)
    blob = (tmp_path / "a.h5").read_bytes()
    (tmp_path / "t.h5").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(DatasetError, match="truncated|corrupt"):
        load_dataset(tmp_path / "t.h5")


def test_error_missing_dataset(tmp_path: Path) -> None:
    with h5py.File(tmp_path / "m.h5", "w") as f:
        f["exchange/other"] = np.zeros(3)
    with pytest.raises(DatasetError, match="missing dataset"):
        load_dataset(tmp_path / "m.h5")
    with h5py.File(tmp_path / "n.h5", "w") as f:
        f["exchange/data"] = np.zeros((3, 1, 8), dtype=np.float32)
    with pytest.raises(DatasetError, match="theta"):
        inspect_dataset(tmp_path / "n.h5")


def test_error_shape_disagrees_with_geometry(tmp_path: Path, rng: np.random.Generator) -> None:
    write_data_exchange(tmp_path / "a.h5", _sino(rng), THETA)
    wrong = geometry_to_json(default_geometry("parallel2d", size=20, angles=12))
    with pytest.raises(DatasetError, match="disagrees"):
        load_dataset(tmp_path / "a.h5", geometry=wrong)
    with pytest.raises(DatasetError, match="disagrees"):
        inspect_dataset(tmp_path / "a.h5", geometry=wrong)


def test_error_nan_inf(tmp_path: Path, rng: np.random.Generator) -> None:
    data = _sino(rng)
    data[6, 0, 3] = np.nan
    write_data_exchange(tmp_path / "a.h5", data, THETA)
    with pytest.raises(DatasetError, match="NaN"):
        load_dataset(tmp_path / "a.h5")
    with pytest.raises(DatasetError, match="NaN"):
        inspect_dataset(tmp_path / "a.h5")


def test_error_data_too_large_to_be_line_integrals(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    # finite float32, but sums of squares overflow inside the solvers (NaN volumes, exit 0)
    write_data_exchange(tmp_path / "a.h5", _sino(rng) * np.float32(1e18), THETA)
    for check in (load_dataset, inspect_dataset):
        with pytest.raises(DatasetError, match="rescale"):
            check(tmp_path / "a.h5")
    one = _sino(rng)
    one[3] = 3e38  # not a projection inspect samples: load (every job, the CLI) still refuses
    write_data_exchange(tmp_path / "b.h5", one, THETA)
    inspect_dataset(tmp_path / "b.h5")
    with pytest.raises(DatasetError, match="up to 3e\\+38"):
        load_dataset(tmp_path / "b.h5")
    faint = _sino(rng) * np.float32(1e-25)  # underflows float32 in the solvers: zero volumes
    write_data_exchange(tmp_path / "d.h5", faint, THETA)
    with pytest.raises(DatasetError, match="below 1e-10"):
        load_dataset(tmp_path / "d.h5")
    some_faint = _sino(rng)
    some_faint[[0, 6, 11]] *= np.float32(1e-25)  # faint sampled projections beside normal ones
    write_data_exchange(tmp_path / "e.h5", some_faint, THETA)
    inspect_dataset(tmp_path / "e.h5")
    load_dataset(tmp_path / "e.h5")
    counts = (_sino(rng) * 60000).astype(np.uint16)  # raw counts without flats stay allowed
    write_data_exchange(tmp_path / "c.h5", counts, THETA)
    assert load_dataset(tmp_path / "c.h5").data.max() > 1000


def test_error_empty_angle_list(tmp_path: Path) -> None:
    write_data_exchange(tmp_path / "e.h5", np.zeros((0, 1, 8), np.float32), [])
    with pytest.raises(DatasetError, match="empty angle list"):
        load_dataset(tmp_path / "e.h5", geometry=None)


def test_error_unsupported_dtype(tmp_path: Path) -> None:
    with h5py.File(tmp_path / "c.h5", "w") as f:
        f["exchange/data"] = np.zeros((12, 1, 8), dtype=np.complex64)
        f["exchange/theta"] = THETA
    with pytest.raises(DatasetError, match="dtype"):
        load_dataset(tmp_path / "c.h5")


def test_error_too_large(tmp_path: Path, rng: np.random.Generator, monkeypatch) -> None:
    write_data_exchange(tmp_path / "a.h5", _sino(rng, rows=4), THETA)
    with pytest.raises(DatasetError, match="too large"):
        load_dataset(tmp_path / "a.h5", max_bytes=1000)
    monkeypatch.setenv("TOMOSEG_MAX_DATASET_BYTES", "1000")
    with pytest.raises(DatasetError, match="too large"):
        inspect_dataset(tmp_path / "a.h5")


def test_error_bad_geometry_and_missing_sidecar(tmp_path: Path, rng: np.random.Generator) -> None:
    write_data_exchange(tmp_path / "a.h5", _sino(rng), THETA)
    with pytest.raises(DatasetError, match="invalid geometry"):
        load_dataset(tmp_path / "a.h5", geometry={"version": 1, "type": "parallel2d"})
    np.save(tmp_path / "lone.npy", np.zeros((12, 16), np.float32))
    with pytest.raises(DatasetError, match="geometry JSON"):
        load_dataset(tmp_path / "lone.npy")
    (tmp_path / "bad.npy").write_bytes(b"nonsense")
    with pytest.raises(DatasetError, match="npy"):
        load_dataset(tmp_path / "bad.npy")
    assert isinstance(DatasetError("x"), ValueError)
    json.dumps(inspect_dataset(tmp_path / "a.h5"))  # JSON-safe for the service


@pytest.mark.parametrize("kind", ["fan2d", "cone3d"])
def test_divergent_geometries_round_trip(tmp_path: Path, kind: str) -> None:
    from algorithms.io.exchange import write_simulated

    geo = default_geometry(kind, size=12, angles=6)
    sim = simulate("shepp_logan", SimulationRequest(geometry=geo))
    path, _ = write_simulated(tmp_path / "d.h5", sim)
    ds = load_dataset(path)
    assert ds.geometry.type == kind and ds.data.shape == geo.data_shape
    np.testing.assert_array_equal(ds.data, sim.data)


@pytest.mark.parametrize(
    ("kind", "phantom", "angles", "arc", "offset", "method", "tolerance"),
    [
        # a limited parallel arc: Vo's half-turn method cannot, the centre-of-mass fit can
        ("parallel2d", "six_materials", 60, 120, -1.5, "centre-of-mass", 0.5),
        # a 230-degree fan short scan: conjugate rays (the centre-of-mass fit was 1.9 px off)
        ("fan2d", "shepp_logan", 115, 230, 2.0, "fan-conjugate", 0.1),
        # full turns on offset ("half-acquisition") detectors, the object cut at the short
        # side: Vo's method and the centre of mass found 18 px for a true 24
        ("parallel2d", "shepp_logan", 120, 360, 16.0, "parallel-conjugate", 0.1),
        ("fan2d", "shepp_logan", 120, 360, -20.0, "fan-conjugate", 0.1),
    ],
)
def test_auto_centre_picks_the_method_the_scan_allows(
    tmp_path: Path, kind, phantom, angles, arc, offset, method, tolerance
) -> None:
    geo = default_geometry(
        kind, size=48 if kind == "parallel2d" else 64, angles=angles, arc_deg=arc
    )
    geo = geo.with_center_offset(offset)
    sim = simulate(phantom, SimulationRequest(geometry=geo))
    auto = geometry_to_json(geo)
    auto["center_offset"] = "auto"
    write_data_exchange(tmp_path / "a.h5", sim.data, np.rad2deg(geo.angles_array()), auto)
    ds = load_dataset(tmp_path / "a.h5")
    assert ds.meta["center_offset_method"] == method
    assert abs(ds.meta["center_offset_used"] - offset) < tolerance


# ------------------------------------------------------------------ flats, darks and angles
def _raw_exchange(path: Path, white: np.ndarray, dark: np.ndarray) -> None:
    counts = np.full((len(THETA), 1, 16), 500.0, np.float32)
    write_data_exchange(path, counts, THETA, white=white, dark=dark)


@pytest.mark.parametrize("which", ["white", "dark"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_error_nan_inf_in_exchange_flat_or_dark(tmp_path: Path, which: str, bad: float) -> None:
    fields = {"white": np.full((3, 1, 16), 1000.0), "dark": np.full((2, 1, 16), 10.0)}
    fields[which][1, 0, 5] = bad
    _raw_exchange(tmp_path / "r.h5", fields["white"], fields["dark"])
    match = rf"/exchange/data_{which} contains NaN or Inf values"
    with pytest.raises(DatasetError, match=match):
        load_dataset(tmp_path / "r.h5")
    with pytest.raises(DatasetError, match=match):
        inspect_dataset(tmp_path / "r.h5")


@pytest.mark.parametrize("which", ["flats", "darks"])
def test_error_nan_in_nxtomo_flat_or_dark(tmp_path: Path, which: str) -> None:
    frames = {"flats": np.full((3, 1, 16), 1000.0), "darks": np.full((2, 1, 16), 10.0)}
    frames[which][0, 0, 0] = np.nan
    counts = np.full((len(THETA), 1, 16), 500.0)
    write_nxtomo(tmp_path / "n.nxs", counts, THETA, **frames)
    key = 1 if which == "flats" else 2
    match = rf"{which[:-1]} stack \(image_key {key}\) contains NaN or Inf values"
    with pytest.raises(DatasetError, match=match):
        load_dataset(tmp_path / "n.nxs")
    with pytest.raises(DatasetError, match=match):
        inspect_dataset(tmp_path / "n.nxs")


def test_inspect_samples_large_flats_within_its_bound(tmp_path: Path, monkeypatch) -> None:
    import algorithms.io.datasets as datasets

    white = np.full((3, 4, 16), 1000.0)
    white[:, 3, :] = np.nan  # only in the last detector row
    counts = np.full((len(THETA), 4, 16), 500.0, np.float32)
    write_data_exchange(tmp_path / "r.h5", counts, THETA, white=white, dark=np.zeros((2, 4, 16)))
    monkeypatch.setattr(datasets, "INSPECT_FIELD_BYTES", 3 * 16 * 8)  # one row of the flats
    assert inspect_dataset(tmp_path / "r.h5")["raw"]  # the sample misses it...
    with pytest.raises(DatasetError, match="data_white contains NaN"):
        load_dataset(tmp_path / "r.h5")  # ...the load never does


@pytest.mark.parametrize("which,kind", [("white", "flat"), ("dark", "dark")])
def test_error_empty_flat_or_dark_stack(tmp_path: Path, which: str, kind: str) -> None:
    fields = {"white": np.full((3, 1, 16), 1000.0), "dark": np.full((2, 1, 16), 10.0)}
    fields[which] = np.zeros((0, 1, 16))
    _raw_exchange(tmp_path / "r.h5", fields["white"], fields["dark"])
    match = rf"/exchange/data_{which} holds no {kind} frames"
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no mean of an empty stack
        with pytest.raises(DatasetError, match=match):
            load_dataset(tmp_path / "r.h5")
    with pytest.raises(DatasetError, match=match):
        inspect_dataset(tmp_path / "r.h5")


def test_error_flat_that_is_not_a_frame_stack(tmp_path: Path) -> None:
    _raw_exchange(tmp_path / "r.h5", np.ones((2, 1, 16)), np.zeros((2, 1, 16)))
    with h5py.File(tmp_path / "r.h5", "a") as f:
        del f["exchange/data_white"]
        f["exchange/data_white"] = np.ones(16)
    with pytest.raises(DatasetError, match=r"/exchange/data_white has shape \(16,\)"):
        inspect_dataset(tmp_path / "r.h5")


def test_error_nan_in_raw_float_projections(tmp_path: Path) -> None:
    counts = np.full((len(THETA), 1, 16), 500.0, np.float32)
    counts[4, 0, 2] = np.nan  # -log would clip it to a finite value and hide it
    write_data_exchange(
        tmp_path / "r.h5", counts, THETA, white=np.full((2, 1, 16), 1e3), dark=np.zeros((2, 1, 16))
    )
    with pytest.raises(DatasetError, match="/exchange/data contains 1 NaN or Inf values"):
        load_dataset(tmp_path / "r.h5")


@pytest.mark.parametrize(
    "theta",
    [np.array([b"a", b"b"] * 6), np.array(["0"] * 12, dtype=h5py.string_dtype())],
    ids=["bytes", "strings"],
)
def test_error_non_numeric_exchange_theta(tmp_path: Path, rng, theta: np.ndarray) -> None:
    with h5py.File(tmp_path / "t.h5", "w") as f:
        f["exchange/data"] = _sino(rng)
        f["exchange/theta"] = theta
    for read in (load_dataset, inspect_dataset):
        with pytest.raises(DatasetError, match=r"/exchange/theta must hold numbers \(degrees\)"):
            read(tmp_path / "t.h5")


def test_error_non_finite_angles(tmp_path: Path, rng: np.random.Generator) -> None:
    theta = THETA.copy()
    theta[3] = np.nan
    write_data_exchange(tmp_path / "t.h5", _sino(rng), theta)
    with pytest.raises(DatasetError, match=r"/exchange/theta must hold numbers.*NaN or Inf"):
        load_dataset(tmp_path / "t.h5")
    angles = THETA.copy()
    angles[0] = np.inf
    write_nxtomo(tmp_path / "n.nxs", _sino(rng), angles)
    with pytest.raises(DatasetError, match=r"rotation_angle must hold numbers.*NaN or Inf"):
        inspect_dataset(tmp_path / "n.nxs")


def test_nxtomo_flat_angles_may_be_nan(tmp_path: Path, rng: np.random.Generator) -> None:
    write_nxtomo(
        tmp_path / "n.nxs", _sino(rng), THETA, flats=np.ones((2, 1, 16)), darks=np.zeros((2, 1, 16))
    )
    with h5py.File(tmp_path / "n.nxs", "a") as f:
        rot = f["entry/sample/rotation_angle"]
        rot[:4] = np.nan  # angles of flats and darks mean nothing
    assert load_dataset(tmp_path / "n.nxs").data.shape == (12, 16)


def test_error_non_numeric_nxtomo_rotation_angle(tmp_path: Path, rng: np.random.Generator) -> None:
    write_nxtomo(tmp_path / "n.nxs", _sino(rng), THETA)
    with h5py.File(tmp_path / "n.nxs", "a") as f:
        del f["entry/sample/rotation_angle"]
        f["entry/sample/rotation_angle"] = np.array([b"x"] * len(THETA))
    with pytest.raises(DatasetError, match=r"rotation_angle must hold numbers \(degrees\)"):
        load_dataset(tmp_path / "n.nxs")


@pytest.mark.parametrize("units", ["rad", "radian", "radians", b"rad"])
def test_exchange_theta_units_rad_is_converted(tmp_path: Path, rng, units: str | bytes) -> None:
    write_data_exchange(tmp_path / "r.h5", _sino(rng), np.deg2rad(THETA))
    with h5py.File(tmp_path / "r.h5", "a") as f:
        f["exchange/theta"].attrs["units"] = units
    ds = load_dataset(tmp_path / "r.h5")
    np.testing.assert_allclose(np.rad2deg(ds.geometry.angles_array()), THETA, atol=1e-9)
    info = inspect_dataset(tmp_path / "r.h5")
    np.testing.assert_allclose(info["geometry"]["angles_deg"], THETA, atol=1e-9)


# ------------------------------------------------------------------ .npy layouts and messages
def test_npy_single_sinogram_in_the_exchange_layout(tmp_path: Path, rng) -> None:
    geo = geometry_to_json(default_geometry("parallel2d", size=16, angles=12))
    write_npy_with_geometry(tmp_path / "s.npy", _sino(rng), geo)  # (angles, 1, cols)
    ds = load_dataset(tmp_path / "s.npy")
    assert ds.kind == "projections" and ds.data.shape == (12, 16)
    assert ds.data.flags.writeable  # not the read-only memmap (torch warns on those)
    assert inspect_dataset(tmp_path / "s.npy")["shape"] == [12, 16]
    fan = {**geo, "type": "fan2d", "source_origin": 32.0, "origin_detector": 16.0}
    assert load_dataset(tmp_path / "s.npy", geometry=fan).data.shape == (12, 16)
    # a 3D array whose middle axis is the angles stays a spectral (bins, angles, det) stack
    write_npy_with_geometry(tmp_path / "b.npy", rng.random((3, 12, 16)), geo)
    spectral = load_dataset(tmp_path / "b.npy")
    assert spectral.kind == "spectral" and spectral.data.shape == (3, 12, 16)
    one_angle = geometry_to_json(default_geometry("parallel2d", size=16, angles=1))
    write_npy_with_geometry(tmp_path / "o.npy", rng.random((3, 1, 16)), one_angle)
    assert load_dataset(tmp_path / "o.npy").data.shape == (3, 1, 16)  # 3 bins, 1 angle


@pytest.mark.parametrize("shape", [(12, 1, 20), (12, 20), (12, 5, 16)])
def test_npy_shape_errors_quote_the_stored_shape(tmp_path: Path, shape: tuple) -> None:
    geo = geometry_to_json(default_geometry("parallel2d", size=16, angles=12))
    write_npy_with_geometry(tmp_path / "w.npy", np.zeros(shape, np.float32), geo)
    match = rf"w\.npy shape \({', '.join(map(str, shape))}\) disagrees"
    with pytest.raises(DatasetError, match=match):
        load_dataset(tmp_path / "w.npy")
    with pytest.raises(DatasetError, match=match):
        inspect_dataset(tmp_path / "w.npy")


def test_size_bound_message_uses_a_readable_unit(tmp_path: Path, rng: np.random.Generator) -> None:
    write_data_exchange(tmp_path / "a.h5", _sino(rng, rows=4), THETA)  # 3072 bytes of float32
    with pytest.raises(DatasetError, match=r"3\.07 kB to read, the bound is 512 bytes"):
        load_dataset(tmp_path / "a.h5", max_bytes=512)
    with pytest.raises(DatasetError, match=r"3\.07 kB, the bound is 2\.05 kB"):
        inspect_dataset(tmp_path / "a.h5", max_bytes=2048)


@pytest.mark.parametrize(
    ("energies", "edges", "needle"),
    [
        ([40.0, 60.0], None, "has 2 values but /exchange/data has 3 bins"),
        ([40.0, np.nan, 80.0], None, "positive finite"),
        ([40.0, -60.0, 80.0], None, "positive finite"),
        ([40.0, 60.0, 80.0], [30.0, 50.0, 70.0], "3 bins need 4"),
        ([40.0, 60.0, 80.0], [90.0, 70.0, 50.0, 30.0], "increasing"),
        ([40.0, 60.0, 80.0], [30.0, 45.0, 50.0, 90.0], "inside its bins"),
    ],
)
def test_spectral_bins_are_checked_when_the_file_is_opened(
    tmp_path: Path, rng: np.random.Generator, energies, edges, needle
) -> None:
    """Wrong energies are refused by inspection (the upload check) as by load: before, a NaN
    energy reached calibration.json and short edges were silently replaced."""
    data = rng.random((3, 12, 1, 16)).astype(np.float32)
    path = write_data_exchange(
        tmp_path / "s.h5", data, THETA, energies_kev=energies, energy_edges_kev=edges
    )
    for read in (inspect_dataset, load_dataset):
        with pytest.raises(DatasetError, match=needle):
            read(path)


def test_energies_with_projection_data_and_mismatched_flats_are_refused(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    path = tmp_path / "e.h5"
    write_data_exchange(path, _sino(rng), THETA)
    with h5py.File(path, "a") as f:
        f["exchange/energy_kev"] = [40.0, 60.0]
    with pytest.raises(DatasetError, match="spectral data are"):
        inspect_dataset(path)
    counts = np.full((len(THETA), 8, 16), 500.0, np.float32)
    write_data_exchange(
        tmp_path / "r.h5",
        counts,
        THETA,
        white=np.full((3, 4, 16), 1000.0, np.float32),
        dark=np.full((2, 8, 16), 10.0, np.float32),
    )
    with pytest.raises(DatasetError, match="/exchange/data_white has shape"):
        inspect_dataset(tmp_path / "r.h5")


def test_file_geometry_problems_are_named_and_a_request_geometry_overrides_them(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    sino = _sino(rng)
    given = geometry_to_json(default_geometry("parallel2d", size=16, angles=len(THETA)))
    # a broken embedded geometry matters only when it is the one used
    path = write_data_exchange(tmp_path / "b.h5", sino, THETA)
    with h5py.File(path, "a") as f:
        f["tomoseg/geometry"] = "{not json"
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_dataset(path)
    assert load_dataset(path, geometry=given).data.shape == (12, 16)
    # the file's own geometry contradicting its theta: refused, naming both
    wrong = dict(given, angles_deg={"start": 0, "stop": 360, "count": len(THETA)})
    write_data_exchange(tmp_path / "w.h5", sino, THETA, geometry_json=wrong)
    with pytest.raises(DatasetError, match="angles_deg and the file's /exchange/theta disagree"):
        inspect_dataset(tmp_path / "w.h5")
    assert load_dataset(tmp_path / "w.h5", geometry=wrong).geometry.num_angles == 12
    # a theta of the wrong length is named as such
    write_data_exchange(tmp_path / "t.h5", sino, THETA[:-2])
    with pytest.raises(DatasetError, match="12 projections but /exchange/theta has 10 angles"):
        load_dataset(tmp_path / "t.h5")
    # a text file called .npy is not "pickled data"
    (tmp_path / "notes.npy").write_text("angles, det\n")
    with pytest.raises(DatasetError, match="no NumPy header"):
        load_dataset(tmp_path / "notes.npy")


def test_likely_mistakes_are_said_not_refused(tmp_path: Path, rng: np.random.Generator) -> None:
    """theta in radians without a units attribute, and integer counts without flats: the
    contract reads both as given (degrees, line integrals), the dataset says what it assumed."""
    radians = np.linspace(0.0, np.pi, 12, endpoint=False)
    write_data_exchange(tmp_path / "r.h5", _sino(rng), radians)
    (note,) = load_dataset(tmp_path / "r.h5").meta["warnings"]
    assert "units attribute to 'rad'" in note
    counts = (rng.random((len(THETA), 1, 16)) * 1000).astype(np.uint16)
    write_data_exchange(tmp_path / "c.h5", counts, THETA)
    (note,) = load_dataset(tmp_path / "c.h5").meta["warnings"]
    assert "no flats and darks" in note
    write_data_exchange(tmp_path / "ok.h5", _sino(rng), THETA)
    assert load_dataset(tmp_path / "ok.h5").meta["warnings"] == []


def _offset_scan(tmp_path: Path, kind: str, angles_deg: np.ndarray, offset: float, shapes) -> Path:
    """Analytic data of ``shapes`` on a 96-pixel detector, the axis ``offset`` px off centre."""
    from algorithms.geometry import Fan2D, Parallel2D, VolumeGrid
    from algorithms.phantoms.analytic import line_integrals
    from algorithms.rays import ray_bundle

    grid = VolumeGrid(shape=(128, 128), voxel_size=(1.0, 1.0))
    common = {"angles": tuple(np.deg2rad(angles_deg)), "center_offset": offset, "volume": grid}
    geo = (
        Parallel2D(det_count=96, det_spacing=1.0, **common)
        if kind == "parallel2d"
        else Fan2D(
            det_count=96, det_spacing=1.5, source_origin=256.0, origin_detector=128.0, **common
        )
    )
    data = line_integrals(shapes, *ray_bundle(geo))
    auto = geometry_to_json(geo)
    auto["center_offset"] = "auto"
    write_data_exchange(tmp_path / f"{kind}.h5", data[:, None, :], angles_deg, auto)
    return tmp_path / f"{kind}.h5"


@pytest.mark.parametrize("kind", ["parallel2d", "fan2d"])
def test_half_acquisition_centre_with_a_dropped_view_and_a_faint_holder(
    tmp_path: Path, kind: str
) -> None:
    """A dropped frame (uneven steps) sent the parallel estimate to the centre of mass, 6.7 px
    off; a holder at 1-3 % of the peak crossing the edge was not seen as cut (0.8-1.4 px off)."""
    from algorithms.phantoms.analytic import Ellipse

    holder = Ellipse(center=(0.0, 0.0), axes=(56.0, 50.0), value=0.02)
    sample = Ellipse(center=(-5.0, 3.0), axes=(15.0, 15.0), value=1.0)
    angles = np.delete(np.arange(360.0), 100)
    ds = load_dataset(_offset_scan(tmp_path, kind, angles, 20.0, [holder, sample]))
    assert (
        ds.meta["center_offset_method"]
        == f"{'parallel' if kind == 'parallel2d' else 'fan'}-conjugate"
    )
    assert abs(ds.meta["center_offset_used"] - 20.0) < 0.1
    assert not any("centre" in w for w in ds.meta["warnings"])


def test_an_estimate_at_the_edge_of_its_search_is_a_warning(tmp_path: Path) -> None:
    from algorithms.phantoms.analytic import Ellipse

    sample = [Ellipse(center=(5.0, 0.0), axes=(40.0, 35.0), value=0.5)]
    ds = load_dataset(_offset_scan(tmp_path, "parallel2d", np.arange(360.0), 47.0, sample))
    assert any("edge of the range searched" in w for w in ds.meta["warnings"])


def test_pixels_without_signal_are_filled_in_and_named(tmp_path: Path) -> None:
    """Flat not above dark (dead, or a dark brighter than the flat) and a pixel stuck at the
    integer maximum: -log made them 13.8 or -1.2 in every view (a ring, and a column the centre
    estimate locked onto, 7.5 px off)."""
    geo = default_geometry("parallel2d", size=48, angles=60)
    sim = simulate("shepp_logan", SimulationRequest(geometry=geo, photons=2e4, seed=3))
    data, flat, dark = sim.data.copy(), sim.flat.copy(), sim.dark.copy()
    data[:, 0, 20], flat[:, 0, 20], dark[:, 0, 20] = 0, 0, 0  # dead
    dark[:, 0, 10], flat[:, 0, 10], data[:, 0, 10] = 5000, 3000, 4000  # dark above flat
    data[:, 0, 30] = np.iinfo(data.dtype).max  # stuck at saturation, its flat is normal
    auto = geometry_to_json(geo)
    auto["center_offset"] = "auto"
    write_data_exchange(tmp_path / "bad.h5", data, THETA_OF(geo), auto, flat, dark)
    ds = load_dataset(tmp_path / "bad.h5")
    (note,) = [w for w in ds.meta["warnings"] if "no usable signal" in w]
    assert note.startswith("3 detector pixel(s)") and "1 saturated" in note
    for col in (10, 20, 30):  # close to the clean line integrals again
        assert np.abs(ds.data[:, col] - sim.clean[:, col]).max() < 0.15
    assert abs(ds.meta["center_offset_used"]) < 0.3


def test_transmissions_given_as_line_integrals_are_a_warning(tmp_path: Path) -> None:
    geo = default_geometry("parallel2d", size=32, angles=24)
    sim = simulate("shepp_logan", SimulationRequest(geometry=geo))
    transmission = np.exp(-sim.data).astype(np.float32)
    write_data_exchange(tmp_path / "t.h5", transmission, THETA_OF(geo), geometry_to_json(geo))
    ds = load_dataset(tmp_path / "t.h5")
    assert any("looks like transmissions" in w for w in ds.meta["warnings"])
    write_data_exchange(tmp_path / "p.h5", sim.data, THETA_OF(geo), geometry_to_json(geo))
    assert not any("transmissions" in w for w in load_dataset(tmp_path / "p.h5").meta["warnings"])


def THETA_OF(geo) -> np.ndarray:  # noqa: N802 - reads like the module's THETA
    return np.rad2deg(geo.angles_array())


def test_nxtomo_names_the_missing_reference_and_unknown_keys(tmp_path: Path) -> None:
    geo = default_geometry("parallel2d", size=24, angles=12)
    sim = simulate("ring", SimulationRequest(geometry=geo, photons=2e4, seed=2))
    write_nxtomo(tmp_path / "k.nxs", sim.data, THETA, flats=sim.flat, darks=sim.dark)
    with h5py.File(tmp_path / "k.nxs", "a") as f:
        keys = f["entry/instrument/detector/image_key"]
        k = keys[()]
        k[-1] = 7  # not an NXtomo key
        keys[...] = k
    ds = load_dataset(
        tmp_path / "k.nxs", geometry=geometry_to_json(geo.with_angles(geo.angles[:-1]))
    )
    assert any("keys [7] that NXtomo does not define" in w for w in ds.meta["warnings"])
    with h5py.File(tmp_path / "k.nxs", "a") as f:
        keys = f["entry/instrument/detector/image_key"]
        k = keys[()]
        k[-1] = -1  # alignment: the contract's key, skipped without a warning
        keys[...] = k
    ds = load_dataset(
        tmp_path / "k.nxs", geometry=geometry_to_json(geo.with_angles(geo.angles[:-1]))
    )
    assert not any("does not define" in w for w in ds.meta["warnings"])
    write_nxtomo(tmp_path / "f.nxs", sim.data, THETA, flats=sim.flat)
    with pytest.raises(DatasetError, match=r"has flats \(image_key 1\) but no darks"):
        load_dataset(tmp_path / "f.nxs")
