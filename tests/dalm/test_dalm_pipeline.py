"""DALM end to end: the pipeline (service job) and ``tomoseg reconstruct --algorithm dalm`` write the same files."""

import json

import h5py
import numpy as np
import pytest

from algorithms.geometry import Parallel2D, VolumeGrid
from algorithms.geometry_schema import geometry_to_json
from algorithms.io.exchange import write_data_exchange
from algorithms.metrics import dice
from algorithms.phantoms.materials import five_disks
from algorithms.simulate import simulate_dataset
from workers.catalog import catalog, get_entry
from workers.params.dalm import DALMParams
from workers.pipelines.context import JobContext
from workers.pipelines.dalm import run, solver_params

ARTIFACTS = ("segmentation.h5", "mesh.glb", "alm.json", "convergence.json")


@pytest.fixture
def dataset(tmp_path):
    n = 48
    geometry = Parallel2D(
        angles=tuple(np.linspace(0.0, np.pi, 24, endpoint=False)),
        det_count=n,
        volume=VolumeGrid(shape=(n, n), voxel_size=(0.5, 0.5)),
        det_spacing=0.5,
    )
    sim = simulate_dataset(five_disks(), geometry, noise=0.0, seed=0)
    path = tmp_path / "disks.h5"
    write_data_exchange(
        path, sim.data, np.rad2deg(geometry.angles_array()), geometry_to_json(geometry)
    )
    return path, sim


def test_dalm_is_in_the_catalogue_with_paper_defaults():
    entry = get_entry("dalm")
    assert entry.pipeline == "workers.pipelines.dalm:run"
    params = DALMParams()
    assert (params.l0, params.alpha, params.pdhg_iterations, params.l1, params.tau) == (
        4.0,
        8.0,
        200,
        4.0,
        0.2,
    )
    assert params.iterations == 500 and params.init == "auto" and params.lam == 0.3
    assert params.wedge_lambda is True and params.tv_weights == [0.01, 0.003, 0.001]
    assert (params.sampling, params.edge_points) == ("edge", 4)
    assert solver_params(DALMParams(sampling="vertex")).sampling == "vertex"
    for field, bad in (("sampling", "mid"), ("edge_points", 0), ("edge_points", 17)):
        with pytest.raises(ValueError):
            DALMParams.model_validate({field: bad})
    for bad in ([], [0.0], [0.1] * 7, [2.0]):
        with pytest.raises(ValueError):
            DALMParams.model_validate({"tv_weights": bad})
    assert DALMParams.model_validate({"lambda": 0.5}).lam == 0.5
    with pytest.raises(ValueError):
        DALMParams.model_validate({"materials": 1})
    assert "dalm" in catalog()


def _check_outputs(outdir, sim):
    for name in ARTIFACTS:
        assert (outdir / name).is_file(), name
    with h5py.File(outdir / "segmentation.h5") as f:
        labels = f["labels"][...]
        mu = f["attenuations"][...]
        image = f["volume"][...]
    assert labels.shape == (48, 48) and labels.dtype == np.uint8
    truth_mu = float(sim.attenuations[1])
    assert abs(mu[1] - truth_mu) < 0.1 * truth_mu  # per mm, not per pixel
    np.testing.assert_allclose(image, mu[labels])
    alm = json.loads((outdir / "alm.json").read_text())
    assert {"vertices", "triangles", "labels", "attenuations"} <= alm.keys()
    assert np.abs(np.asarray(alm["vertices"])).max() <= 12.0 + 1e-9  # mm: half of 48 * 0.5
    conv = json.loads((outdir / "convergence.json").read_text())
    assert conv["records"] and "residual" in conv["records"][0]
    assert "mean_displacement" in conv["records"][-1]
    assert sum(start["chosen"] for start in conv["starts"]) == 1
    import trimesh

    scene = trimesh.load(outdir / "mesh.glb")
    assert len(scene.geometry) == 2  # background and the disks
    return labels


def test_pipeline_and_cli_write_the_same_outputs(dataset, tmp_path):
    path, sim = dataset
    events = []
    ctx = JobContext(
        dataset_path=path, outdir=tmp_path / "job", progress=lambda **kw: events.append(kw)
    )
    summary = run(ctx, DALMParams(init="circle", iterations=120))
    json.dumps(summary)
    assert summary["labels_present"] == [0, 1]
    assert summary["iterations"] >= 1 and events[-1]["fraction"] == 1.0
    labels_job = _check_outputs(tmp_path / "job", sim)

    from service.cli import main

    code = main(
        [
            "reconstruct",
            str(path),
            "--algorithm",
            "dalm",
            "--param",
            "init=circle",
            "--param",
            "iterations=120",
            "-o",
            str(tmp_path / "cli"),
            "-q",
        ]
    )
    assert code == 0
    labels_cli = _check_outputs(tmp_path / "cli", sim)
    np.testing.assert_array_equal(labels_job, labels_cli)


def test_pipeline_default_init(dataset, tmp_path):
    """The default init=auto (pixel TV on this full scan) through the job pipeline, mm units."""
    path, sim = dataset
    ctx = JobContext(dataset_path=path, outdir=tmp_path / "auto", progress=lambda **kw: None)
    summary = run(ctx, DALMParams(iterations=60))
    assert summary["iterations"] >= 1
    labels = _check_outputs(tmp_path / "auto", sim)
    assert dice(labels, sim.labels, 1) > 0.9


def test_anisotropic_pixels_are_bad_input_before_any_work(dataset, tmp_path):
    from algorithms.io.datasets import DatasetError

    path, _ = dataset
    with h5py.File(path) as f:
        geometry = json.loads(f["tomoseg/geometry"][()])
    geometry["volume"]["voxel_size"] = [0.5, 1.0]
    geometry["volume"]["shape"] = [48, 24]
    ctx = JobContext(dataset_path=path, outdir=tmp_path / "o", geometry=geometry)
    with pytest.raises(DatasetError, match="square pixels"):
        run(ctx, DALMParams(init="circle", iterations=5))
    assert not (tmp_path / "o" / "segmentation.h5").exists()
