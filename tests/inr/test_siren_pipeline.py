"""The siren catalogue entry and pipeline: parameters, outputs on disk, weights, cancellation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from algorithms.geometry import Parallel2D, VolumeGrid
from algorithms.geometry_schema import geometry_to_json
from algorithms.inr.weights import load_function
from algorithms.io.exchange import write_npy_with_geometry
from algorithms.io.outputs import read_volume
from algorithms.phantoms.analytic import Ellipse, line_integrals
from algorithms.rays import ray_bundle
from workers.catalog import get_entry, load_pipeline
from workers.params.siren import SirenParams
from workers.pipelines.context import JobCancelled, JobContext
from workers.pipelines.siren import CONFIG, WEIGHTS, resolve_settings


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def disk_dataset(tmp_path):
    grid = VolumeGrid(shape=(16, 16), voxel_size=(1.0, 1.0))
    angles = tuple(np.linspace(0.0, np.pi, 8, endpoint=False))
    geometry = Parallel2D(angles=angles, det_count=16, volume=grid)
    data = line_integrals([Ellipse(center=(1.0, 0.0), axes=(5.0, 5.0))], *ray_bundle(geometry))
    path, _ = write_npy_with_geometry(
        tmp_path / "disk.npy", data.astype(np.float32), geometry_to_json(geometry)
    )
    return path


def test_siren_params_presets_and_bounds():
    entry = get_entry("siren")
    assert entry.params is SirenParams and entry.pipeline == "workers.pipelines.siren:run"
    preset, settings = resolve_settings(SirenParams())
    assert preset == "fast" and settings.stratified and settings.lam == 1e-4
    assert resolve_settings(SirenParams(preset="paper"))[1].lam == 5e-4  # paper C Table 1
    preset, settings = resolve_settings(
        SirenParams.model_validate({"preset": "paper", "lambda": 0.0, "iterations": 7})
    )
    assert (preset, settings.lam, settings.iterations, settings.samples) == ("paper", 0.0, 7, 256)
    assert settings.learning_rate == 1e-4 and settings.batch_size == 512
    with pytest.raises(ValidationError):
        SirenParams.model_validate({"samples": 1})
    with pytest.raises(ValidationError):
        SirenParams.model_validate({"layers": 3})
    assert resolve_settings(SirenParams())[1].regulariser_power == 0.5  # eq. 5
    assert resolve_settings(SirenParams(regulariser_power=1.0))[1].regulariser_power == 1.0
    for bad in (0.0, -1.0, 2.5):
        with pytest.raises(ValidationError):
            SirenParams.model_validate({"regulariser_power": bad})
    schema = SirenParams.model_json_schema(by_alias=True)
    assert "lambda" in schema["properties"]


def test_siren_pipeline_writes_volume_weights_and_convergence(tmp_path, disk_dataset):
    params = SirenParams.model_validate(
        {
            "iterations": 20,
            "batch_size": 32,
            "samples": 12,
            "width": 16,
            "upsample": 2,
            "compile": False,
        }
    )
    events: list[dict] = []
    ctx = JobContext(
        dataset_path=disk_dataset, outdir=tmp_path / "out", progress=lambda **kw: events.append(kw)
    )
    summary = load_pipeline(get_entry("siren"))(ctx, params)
    json.dumps(summary)
    assert summary["iterations"] == 20 and summary["shape"] == [32, 32]
    volume, attrs = read_volume(tmp_path / "out" / "volume.h5")
    assert volume.shape == (32, 32) and volume.dtype == np.float32
    assert attrs["algorithm"] == "siren"
    np.testing.assert_allclose(attrs["voxel_size"], [0.5, 0.5])
    # The geometry attribute describes the grid that was sampled, not the coarser input grid.
    assert attrs["geometry"]["volume"] == {"shape": [32, 32], "voxel_size": [0.5, 0.5]}
    assert "rows" in attrs and attrs["rows"] is None
    # The saved function re-samples the stored volume bit for bit.
    function = load_function(tmp_path / "out" / WEIGHTS)
    assert np.array_equal(function.sample(upsample=2), volume)
    config = json.loads((tmp_path / "out" / CONFIG).read_text())
    assert config["network"]["width"] == 16 and config["settings"]["iterations"] == 20
    # every value the preset filled in is reported, under the public parameter names
    assert summary["settings"] == config["settings"]
    assert {"lambda", "batch_size", "samples", "learning_rate", "stratified"} <= set(
        summary["settings"]
    )
    assert "lam" not in summary["settings"]
    records = json.loads((tmp_path / "out" / "convergence.json").read_text())["records"]
    assert records and {"loss", "data", "regulariser"} <= set(records[-1])
    fractions = [e["fraction"] for e in events]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert any(e["stage"] == "siren" for e in events)


def test_siren_pipeline_cancels_between_iterations(tmp_path, disk_dataset):
    seen: list[int] = []

    def progress(**kw) -> None:
        if kw["stage"] == "siren" and kw.get("iteration") is not None:
            seen.append(kw["iteration"])
            if kw["iteration"] >= 3:  # not a report iteration (every 10): cancels at once
                raise JobCancelled()

    params = SirenParams(iterations=500, batch_size=16, samples=8, width=8, compile=False)
    ctx = JobContext(dataset_path=disk_dataset, outdir=tmp_path / "out", progress=progress)
    with pytest.raises(JobCancelled):
        load_pipeline(get_entry("siren"))(ctx, params)
    assert seen == [1, 2, 3]
    assert not (tmp_path / "out" / "volume.h5").exists()
