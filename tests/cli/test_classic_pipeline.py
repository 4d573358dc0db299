"""Classic pipelines: artifacts, quality on analytic data, slab equality, auto centre."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from algorithms.geometry_schema import geometry_to_json
from algorithms.io.exchange import write_simulated
from algorithms.metrics import psnr
from algorithms.simulate import SimulationRequest, default_geometry, simulate
from workers.catalog import catalog
from workers.params.classic import CGLSParams, FBPParams, SARTParams, SIRTParams, TVParams
from workers.pipelines.classic import run
from workers.pipelines.context import JobContext


@pytest.fixture(scope="module")
def sl2d(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    path = tmp_path_factory.mktemp("data") / "sl.h5"
    geo = default_geometry("parallel2d", size=32, angles=45)
    sim = simulate("shepp_logan", SimulationRequest(geometry=geo, noise=0.0))
    write_simulated(path, sim)
    return path, sim.volume


def test_catalog_entries_and_bounds() -> None:
    entries = catalog()
    for name in ("fbp", "sirt", "sart", "cgls", "tv"):
        assert name in entries
    assert entries["fbp"].slab_separable and entries["tv"].slab_separable
    assert not entries["sart"].slab_separable
    with pytest.raises(ValueError):
        SIRTParams(iterations=10_001)
    with pytest.raises(ValueError):
        FBPParams.model_validate({"filter": "box"})
    assert TVParams.model_validate({"lambda": 0.5}).lam == 0.5
    assert "lambda" in TVParams.model_json_schema(by_alias=True)["properties"]


@pytest.mark.parametrize(
    ("params", "min_psnr"),
    [
        (FBPParams(), 20.0),
        (SIRTParams(iterations=50), 20.0),
        (SARTParams(iterations=2), 20.0),
        (CGLSParams(iterations=15), 17.0),
        (TVParams(iterations=40), 20.0),
    ],
)
def test_pipeline_writes_artifacts(sl2d, tmp_path: Path, params, min_psnr: float) -> None:
    path, truth = sl2d
    summary = run(JobContext(dataset_path=path, outdir=tmp_path), params)
    json.dumps(summary)
    with h5py.File(tmp_path / "volume.h5") as f:
        vol = f["volume"][()]
        assert f.attrs["algorithm"] == summary["algorithm"]
        assert json.loads(f.attrs["geometry"])["type"] == "parallel2d"
        assert "center_offset_used" in f.attrs
    assert psnr(vol, truth) > min_psnr
    conv = json.loads((tmp_path / "convergence.json").read_text())
    assert conv["algorithm"] == summary["algorithm"]
    if not isinstance(params, FBPParams):
        assert len(conv["records"]) >= 1 and conv["records"][-1]["residual"] is not None
    if isinstance(params, SIRTParams | SARTParams | CGLSParams):
        # the data misfit relative to the data: the same meaning in every method's records
        # and the last record is the final image's (SIRT lagged one iteration, SART one sweep)
        last = conv["records"][-1]["relative_residual"]
        assert last == pytest.approx(summary["final_relative_residual"], rel=1e-3)
        assert conv["records"][0]["relative_residual"] < 1.0  # not the zero start
    if isinstance(params, SARTParams):  # subsets=None resolved and reported
        assert summary["subsets_used"] == 45


@pytest.mark.parametrize(
    "params",
    # TV runs the same per-slice loop (its lambda is per slice too); left out for test time
    [FBPParams(), SIRTParams(iterations=10), CGLSParams(iterations=5)],
)
def test_slab_equals_the_same_rows_of_the_full_volume(tmp_path: Path, params) -> None:
    geo = default_geometry("parallel3d", size=8, angles=12)
    sim = simulate("shepp_logan_3d", SimulationRequest(geometry=geo, noise=0.01, seed=1))
    data_path, _ = write_simulated(tmp_path / "v.h5", sim)
    run(JobContext(dataset_path=data_path, outdir=tmp_path / "full"), params)
    summary = run(JobContext(dataset_path=data_path, outdir=tmp_path / "slab", rows=(3, 5)), params)
    assert summary["rows"] == [3, 5] and summary["shape"] == [2, 8, 8]
    with h5py.File(tmp_path / "full/volume.h5") as f, h5py.File(tmp_path / "slab/volume.h5") as g:
        np.testing.assert_allclose(g["volume"][()], f["volume"][3:5], atol=1e-4)


def test_auto_centre_is_resolved_and_reported(tmp_path: Path) -> None:
    geo = default_geometry("parallel2d", size=32, angles=60).with_center_offset(1.5)
    sim = simulate("two_materials", SimulationRequest(geometry=geo))
    data_path, _ = write_simulated(tmp_path / "c.h5", sim)
    auto = geometry_to_json(geo)
    auto["center_offset"] = "auto"
    summary = run(JobContext(dataset_path=data_path, outdir=tmp_path, geometry=auto), FBPParams())
    assert summary["center_offset_estimated"]
    assert abs(summary["center_offset_used"] - 1.5) < 0.5


def test_every_slab_finds_the_same_auto_centre(tmp_path: Path) -> None:
    geo = default_geometry("parallel3d", size=16, angles=40).with_center_offset(1.0)
    sim = simulate("shepp_logan_3d", SimulationRequest(geometry=geo))
    data_path, _ = write_simulated(tmp_path / "a.h5", sim)
    auto = geometry_to_json(geo)
    auto["center_offset"] = "auto"
    used = []
    for rows in (None, (0, 4), (12, 16)):
        out = tmp_path / f"o{rows}"
        used.append(
            run(
                JobContext(dataset_path=data_path, outdir=out, geometry=auto, rows=rows),
                FBPParams(),
            )["center_offset_used"]
        )
    assert used[0] == used[1] == used[2]
    assert abs(used[0] - 1.0) < 0.5


@pytest.mark.parametrize("params", [SIRTParams(iterations=20), CGLSParams(iterations=8)])
def test_parallel3d_with_coarser_slices_than_rows_uses_the_3d_operator(
    tmp_path: Path, params
) -> None:
    """8 detector rows seeing 4 slices of twice the pitch: not slice-separable, still solvable."""
    from dataclasses import replace

    from algorithms.geometry import VolumeGrid

    fine = default_geometry("parallel3d", size=8, angles=16)
    sim = simulate("shepp_logan_3d", SimulationRequest(geometry=fine, seed=2))
    coarse = replace(fine, volume=VolumeGrid(shape=(4, 8, 8), voxel_size=(2.0, 1.0, 1.0)))
    assert fine.one_slice_per_row and not coarse.one_slice_per_row
    data_path, _ = write_simulated(tmp_path / "v.h5", sim)
    ctx = JobContext(dataset_path=data_path, outdir=tmp_path, geometry=geometry_to_json(coarse))
    summary = run(ctx, params)
    assert summary["shape"] == [4, 8, 8]
    with h5py.File(tmp_path / "volume.h5") as f:
        volume = f["volume"][()]
    # The coarse slices approximate pairs of fine truth slices.
    pairs = 0.5 * (sim.volume[0::2] + sim.volume[1::2])
    assert np.corrcoef(volume.ravel(), pairs.ravel())[0, 1] > 0.8
    assert summary["final_relative_residual"] < 0.4
