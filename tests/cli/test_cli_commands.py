"""`tomoseg simulate` / `tomoseg reconstruct`: outputs, exit codes, one-line errors, help."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from service import cli, cli_reconstruct


def _run(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str, str]:
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sim") / "sl.h5"
    argv = ["simulate", "shepp_logan", "-o", str(path), "--size", "24", "--angles", "20"]
    assert cli.main([*argv, "--noise", "0.01"]) == 0
    return path


def test_simulate_writes_contract_layout_and_truth(dataset: Path) -> None:
    with h5py.File(dataset) as f:
        assert f["exchange/data"].shape == (20, 1, 24)
        assert f["exchange/theta"][1] == pytest.approx(9.0)  # degrees
        geo = json.loads(f["tomoseg/geometry"][()])
        assert geo["type"] == "parallel2d"
    with h5py.File(dataset.with_name("sl.truth.h5")) as t:
        assert t["volume"].shape == (24, 24) and t["labels"].dtype == "uint8"
        assert t["attenuations"].shape[0] == t["materials"].shape[0]


def test_simulate_poisson_and_3d(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "p.h5"
    code, _, _ = _run(
        ["simulate", "ring", "-o", str(out), "--size", "16", "--angles", "8", "--photons", "500"],
        capsys,
    )
    assert code == 0
    with h5py.File(out) as f:
        assert "data_white" in f["exchange"] and "data_dark" in f["exchange"]
    code, _, _ = _run(
        [
            "simulate",
            "shepp_logan_3d",
            "-o",
            str(tmp_path / "c.h5"),
            "--type",
            "cone3d",
            "--size",
            "12",
            "--angles",
            "6",
        ],
        capsys,
    )
    assert code == 0


def test_reconstruct_end_to_end_quiet_when_piped(dataset: Path, tmp_path: Path, capsys) -> None:
    code, out, err = _run(
        [
            "reconstruct",
            str(dataset),
            "--algorithm",
            "sirt",
            "--param",
            "iterations=5",
            "-o",
            str(tmp_path / "o"),
        ],
        capsys,
    )
    assert code == 0 and err == ""  # no progress bar when stderr is not a terminal
    summary = json.loads(out)
    assert summary["iterations"] == 5 and (tmp_path / "o" / "volume.h5").exists()
    assert (tmp_path / "o" / "convergence.json").exists()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--algorithm", "nope"], "unknown algorithm"),
        (["--algorithm", "sirt", "--param", "iterations=0"], "iterations"),
        (["--algorithm", "sirt", "--param", "bogus=1"], "bogus"),
        (["--algorithm", "sirt", "--param", "novalue"], "KEY=VALUE"),
        (["--algorithm", "fbp", "--param", "filter=box"], "filter"),
        (["--algorithm", "fbp", "--rows", "5"], "START:STOP"),
        (["--algorithm", "shape3d"], "accepts parallel3d, cone3d geometries, not parallel2d"),
        (["--algorithm", "dalm", "--rows", "0:1"], "does not take --rows"),
        (["--algorithm", "sart", "--param", "subsets=21"], "exceeds the dataset's 20 angles"),
        (["--algorithm", "fbp", "--reference", "c"], "--reference 'c' is not KEY=VALUE"),
    ],
)
def test_bad_input_exits_2_with_one_line(
    dataset: Path, tmp_path: Path, capsys, argv, needle
) -> None:
    code, _, err = _run(["reconstruct", str(dataset), *argv, "-o", str(tmp_path / "o")], capsys)
    assert code == 2
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_bad_files_exit_2(tmp_path: Path, capsys) -> None:
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    for target in (junk, tmp_path / "missing.h5"):
        code, _, err = _run(
            ["reconstruct", str(target), "--algorithm", "fbp", "-o", str(tmp_path)], capsys
        )
        assert code == 2 and len(err.strip().splitlines()) == 1
    bad_geo = tmp_path / "g.json"
    bad_geo.write_text("{not json")
    code, _, err = _run(
        [
            "reconstruct",
            str(junk),
            "--algorithm",
            "fbp",
            "--geometry",
            str(bad_geo),
            "-o",
            str(tmp_path),
        ],
        capsys,
    )
    assert code == 2 and "JSON" in err
    code, _, err = _run(["simulate", "nope", "-o", str(tmp_path / "x.h5")], capsys)
    assert code == 2 and "unknown phantom" in err


def test_impossible_geometry_exits_2(dataset: Path, tmp_path: Path, capsys) -> None:
    with h5py.File(dataset) as f:
        geo = json.loads(f["tomoseg/geometry"][()])
    off = tmp_path / "off.json"
    off.write_text(json.dumps({**geo, "center_offset": 70}))
    code, _, err = _run(
        ["reconstruct", str(dataset), "-a", "fbp", "--geometry", str(off), "-o", str(tmp_path)],
        capsys,
    )
    assert code == 2 and "outside the 24-pixel detector" in err and len(err.splitlines()) == 1


def test_device_cuda_is_ignored_by_algorithms_that_do_not_use_it(
    dataset: Path, tmp_path: Path, capsys, monkeypatch
) -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: nothing to refuse")
    monkeypatch.setattr("workers.catalog.load_pipeline", lambda entry: lambda ctx, params: {})
    dalm = ["reconstruct", str(dataset), "-a", "dalm", "--device", "cuda", "-o", str(tmp_path)]
    assert _run(dalm, capsys)[0] == 0  # DALM runs on the CPU whatever device says (docs/dalm.md)
    sirt = ["reconstruct", str(dataset), "-a", "sirt", "--device", "cuda", "-o", str(tmp_path)]
    code, _, err = _run(sirt, capsys)
    assert code == 2 and "cuda" in err.lower()


def test_failure_exits_1(dataset: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    def boom(ctx, params):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr("workers.catalog.load_pipeline", lambda entry: boom)
    code, _, err = _run(
        ["reconstruct", str(dataset), "--algorithm", "fbp", "-o", str(tmp_path)], capsys
    )
    assert code == 1 and "disk on fire" in err and "Traceback" not in err


def test_summary_on_stdout_is_strict_json(
    dataset: Path, tmp_path: Path, capsys, monkeypatch
) -> None:
    monkeypatch.setattr(
        "workers.catalog.load_pipeline",
        lambda entry: lambda ctx, params: {"final_relative_residual": float("nan")},
    )
    code, out, _ = _run(["reconstruct", str(dataset), "-a", "cgls", "-o", str(tmp_path)], capsys)
    assert code == 0
    assert json.loads(out, parse_constant=pytest.fail)["final_relative_residual"] is None


def test_shape3d_on_empty_projections_exits_2(tmp_path: Path, capsys) -> None:
    """All-zero data fitted an inverted mesh with a 1e32 residual and exit 0."""
    from algorithms.io.exchange import write_data_exchange

    theta = np.linspace(0.0, 180.0, 6, endpoint=False)
    path = tmp_path / "empty.h5"
    write_data_exchange(path, np.zeros((6, 8, 8), dtype=np.float32), theta)
    code, _, err = _run(
        ["reconstruct", str(path), "-a", "shape3d", "-o", str(tmp_path / "o")], capsys
    )
    assert code == 2 and "no object to fit" in err and len(err.strip().splitlines()) == 1
    one_row = tmp_path / "row.h5"  # failed inside the fit (exit 1) before
    write_data_exchange(
        one_row,
        np.ones((6, 1, 8), dtype=np.float32),
        theta,
        geometry_json={
            "version": 1,
            "type": "parallel3d",
            "angles_deg": list(theta),
            "detector": {"rows": 1, "cols": 8},
        },
    )
    code, _, err = _run(
        ["reconstruct", str(one_row), "-a", "shape3d", "-o", str(tmp_path / "p")], capsys
    )
    assert code == 2 and "at least 2 x 2 pixels" in err


def test_a_seed_beyond_64_bits_is_a_bad_parameter(dataset: Path, tmp_path: Path, capsys) -> None:
    for algorithm in ("siren", "sart"):
        argv = [
            "reconstruct",
            str(dataset),
            "-a",
            algorithm,
            "-p",
            f"seed={2**64}",
            "-o",
            str(tmp_path),
        ]
        code, _, err = _run(argv, capsys)
        assert code == 2 and "seed" in err, (algorithm, err)


def test_help_explains_options_with_examples(capsys) -> None:
    for cmd in ("simulate", "reconstruct"):
        with pytest.raises(SystemExit) as exc:
            cli.main([cmd, "--help"])
        assert exc.value.code == 0
        text = capsys.readouterr().out
        assert "examples:" in text and "tomoseg " + cmd in text
    assert cli_reconstruct.parse_value("3") == 3
    assert cli_reconstruct.parse_value("[1, 2]") == [1, 2]
    assert cli_reconstruct.parse_value("hann") == "hann"
    assert cli_reconstruct.parse_params(["a=1", "b=x=y"]) == {"a": 1, "b": "x=y"}


def test_progress_bar_reports_iteration_and_residual(capsys) -> None:
    bar = cli_reconstruct._Progress(enabled=True)
    bar(stage="sirt", fraction=0.5, iteration=5, iterations=10, message="residual 0.1")
    bar.close()
    err = capsys.readouterr().err
    assert "it 5/10" in err and "residual 0.1" in err and "50%" in err


@pytest.mark.parametrize("phantom", ["shepp_logan_3d", "mesh-star", "core-shell"])
def test_simulate_defaults_to_parallel3d_for_3d_phantoms(
    phantom: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """--help promises parallel3d for 3D phantoms when --type is left out (mesh phantoms too)."""
    out = tmp_path / "m.h5"
    code, _, err = _run(
        ["simulate", phantom, "-o", str(out), "--size", "12", "--angles", "4"], capsys
    )
    assert code == 0, err
    with h5py.File(out) as f:
        assert json.loads(f["tomoseg/geometry"][()])["type"] == "parallel3d"
        assert f["exchange/data"].shape == (4, 12, 12)


def test_projection_algorithm_on_spectral_data_exits_2(tmp_path: Path, capsys) -> None:
    data = tmp_path / "bag.h5"
    argv = ["simulate", "spectral-test", "-o", str(data), "--size", "16", "--angles", "6"]
    assert _run(argv, capsys)[0] == 0
    code, _, err = _run(
        ["reconstruct", str(data), "--algorithm", "sirt", "-o", str(tmp_path / "o")], capsys
    )
    assert code == 2 and "sirt needs projections data, not spectral data" in err


def test_outputs_that_cannot_be_written_exit_2_before_any_work(
    dataset: Path, tmp_path: Path, capsys
) -> None:
    code, _, err = _run(
        ["reconstruct", str(dataset), "--algorithm", "fbp", "-o", str(dataset)], capsys
    )
    assert code == 2 and "is not a folder" in err
    nested = ["reconstruct", str(dataset), "--algorithm", "fbp", "-o", str(dataset / "x")]
    code, _, err = _run(nested, capsys)
    assert code == 2 and "is not a folder" in err
    target = ["reconstruct", str(dataset), "--algorithm", "fbp", "-o", "/proc/tomoseg/x"]
    code, _, err = _run(target, capsys)  # /proc refuses new folders, even to root
    assert code == 2 and "cannot create the folder" in err
    code, _, err = _run(["simulate", "shepp_logan", "-o", "/proc/x.h5", "--size", "16"], capsys)
    assert code == 2 and "cannot be written" in err
    code, _, err = _run(["simulate", "shepp_logan", "-o", str(tmp_path)], capsys)
    assert code == 2 and "is a directory" in err
    code, _, err = _run(
        ["simulate", "shepp_logan", "-o", str(tmp_path / "z.h5"), "--size", "0"], capsys
    )
    assert code == 2 and "size must be >= 4, got 0" in err
    for arc in ("0", "720"):
        argv = ["simulate", "ring", "-o", str(tmp_path / "a.h5"), "--arc", arc]
        code, _, err = _run(argv, capsys)
        assert code == 2 and "--arc must lie in (0, 360]" in err
    null = tmp_path / "null.json"
    null.write_text("null")
    argv = ["reconstruct", str(dataset), "--algorithm", "fbp", "--geometry", str(null)]
    code, _, err = _run([*argv, "-o", str(tmp_path / "o")], capsys)
    assert code == 2 and "must hold a geometry JSON object" in err


def test_usage_errors_are_one_line(capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        cli.main(["simulate", "shepp_logan", "-o", "x.h5", "--type", "cone2d"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and len(err.strip().splitlines()) == 1 and "--help" in err


def test_center_offset_widens_the_default_detector(tmp_path: Path, capsys) -> None:
    """A shifted axis must not push the object off the detector (data for testing "auto")."""
    out = tmp_path / "off.h5"
    argv = ["simulate", "shepp_logan", "-o", str(out), "--size", "32", "--angles", "12"]
    assert _run([*argv, "--center-offset", "2.5"], capsys)[0] == 0
    with h5py.File(out) as f:
        data = f["exchange/data"][()]
    assert data.shape == (12, 1, 38)
    assert np.abs(data[..., [0, -1]]).max() < 1e-6  # nothing reaches the outermost columns


def test_simulate_warns_when_the_phantom_outgrows_a_thin_volume(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    geometry = {
        "version": 1,
        "type": "parallel3d",
        "angles_deg": {"start": 0, "stop": 180, "count": 4},
        "detector": {"rows": 4, "cols": 16, "spacing": [1.0, 1.0]},
        "volume": {"shape": [4, 16, 16], "voxel_size": 1.0},
    }
    g = tmp_path / "thin.json"
    g.write_text(json.dumps(geometry))
    code, out, err = _run(
        ["simulate", "shepp_logan_3d", "-o", str(tmp_path / "t.h5"), "--geometry", str(g)], capsys
    )
    assert code == 0, err
    (note,) = json.loads(out)["warnings"]
    assert "z = " in note and "not in the truth" in note
    assert "warning" in err
    code, out, _ = _run(
        ["simulate", "shepp_logan_3d", "-o", str(tmp_path / "c.h5"), "--size", "16"], capsys
    )
    assert code == 0 and json.loads(out)["warnings"] == []  # a cube holds the whole phantom


@pytest.mark.parametrize(
    ("argv", "warned"),
    [
        (["--type", "cone3d", "--size", "12", "--angles", "4"], True),  # data 35 % off the truth
        (
            ["--type", "parallel3d", "--size", "12", "--angles", "4"],
            False,
        ),  # rows = the grid's height
    ],
)
def test_simulate_warns_when_a_2d_phantom_is_seen_beyond_the_grid_in_z(
    tmp_path: Path, capsys: pytest.CaptureFixture, argv: list[str], warned: bool
) -> None:
    code, out, _ = _run(["simulate", "two_materials", "-o", str(tmp_path / "e.h5"), *argv], capsys)
    notes = json.loads(out)["warnings"]
    assert code == 0 and any("extruded along z" in n for n in notes) == warned, notes
    taller = {  # 8 rows on 4 slices: the outer rows see the endless prism the truth lacks
        "version": 1,
        "type": "parallel3d",
        "angles_deg": [0, 90],
        "detector": {"rows": 8, "cols": 12},
        "volume": {"shape": [4, 12, 12], "voxel_size": 1.0},
    }
    g = tmp_path / "tall.json"
    g.write_text(json.dumps(taller))
    code, out, _ = _run(
        ["simulate", "two_materials", "-o", str(tmp_path / "t.h5"), "--geometry", str(g)], capsys
    )
    assert code == 0 and "rows reach z = ±4" in " ".join(json.loads(out)["warnings"])
