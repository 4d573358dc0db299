"""Output artifacts: contract layout, attributes, atomicity, glb nodes and units."""

import json
import os
import stat
import struct
from pathlib import Path

import h5py
import numpy as np
import pytest

from algorithms.io.gltf import MeshPart, metres_per_unit, write_mesh_glb
from algorithms.io.outputs import (
    NonFiniteResult,
    read_volume,
    write_convergence,
    write_json,
    write_segmentation,
    write_volume,
)

GEO = {
    "version": 1,
    "type": "parallel2d",
    "angles_deg": [0.0, 90.0],
    "detector": {"count": 8, "spacing": 1.0},
    "volume": {"shape": [8, 8], "voxel_size": 0.5},
    "units": "mm",
}


def test_write_volume_layout_and_attributes(tmp_path: Path) -> None:
    vol = np.arange(64, dtype=np.float64).reshape(8, 8)
    out = write_volume(
        tmp_path / "volume.h5",
        vol,
        GEO,
        "fbp",
        "1.0",
        {"filter": "hann"},
        extra_attrs={"center_offset_used": 0.25},
    )
    with h5py.File(out) as f:
        assert f["volume"].dtype == np.float32
        assert json.loads(f.attrs["params"]) == {"filter": "hann"}
        assert json.loads(f.attrs["geometry"])["type"] == "parallel2d"
        assert list(f.attrs["voxel_size"]) == [0.5, 0.5]
        assert f.attrs["units"] == "mm"
    back, attrs = read_volume(out)
    np.testing.assert_array_equal(back, vol.astype(np.float32))
    assert attrs["algorithm"] == "fbp" and attrs["center_offset_used"] == 0.25
    assert not list(tmp_path.glob(".*part"))  # no temporary left behind


def test_a_volume_with_nan_or_inf_is_not_written(tmp_path: Path) -> None:
    vol = np.ones((8, 8), dtype=np.float32)
    vol[2, 3], vol[5, 5] = np.nan, np.inf
    with pytest.raises(NonFiniteResult, match="2 NaN or Inf voxels of 64"):
        write_volume(tmp_path / "volume.h5", vol, GEO, "cgls", "1", {})
    assert not list(tmp_path.iterdir())


def test_failed_write_leaves_previous_file(tmp_path: Path) -> None:
    target = tmp_path / "volume.h5"
    write_volume(target, np.ones((4, 4)), GEO, "fbp", "1", {})
    before = target.read_bytes()
    with pytest.raises(ValueError):
        write_volume(target, np.ones(4), GEO, "fbp", "1", {})
    with pytest.raises(TypeError):  # unserialisable params fail mid-write
        write_volume(target, np.ones((4, 4)), GEO, "fbp", "1", {"bad": object()})
    assert target.read_bytes() == before
    assert not list(tmp_path.glob(".*part"))


def test_write_segmentation_defaults_volume_from_labels(tmp_path: Path) -> None:
    labels = np.zeros((6, 6), dtype=int)
    labels[2:4, 2:4] = 2
    labels[0, :] = 1
    out = write_segmentation(tmp_path / "segmentation.h5", labels, [0.0, 0.5, 1.5])
    with h5py.File(out) as f:
        assert f["labels"].dtype == np.uint8
        assert f["attenuations"].dtype == np.float32
        assert f["volume"][2, 2] == pytest.approx(1.5) and f["volume"][0, 3] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="attenuation"):
        write_segmentation(tmp_path / "bad.h5", labels, [0.0, 1.0])


def test_segmentation_and_volume_store_the_algorithm_the_same_way(tmp_path: Path) -> None:
    extra = {"algorithm": "dalm", "algorithm_version": "1.1.0", "iterations": 3}
    seg = write_segmentation(tmp_path / "s.h5", np.zeros((2, 2), int), [0.0], extra_attrs=extra)
    vol = write_volume(tmp_path / "v.h5", np.zeros((2, 2)), None, "dalm", "1.1.0")
    with h5py.File(seg) as s, h5py.File(vol) as v:
        for key in ("algorithm", "algorithm_version"):
            assert s.attrs[key] == v.attrs[key]
        assert s.attrs["algorithm"] == "dalm" and json.loads(s.attrs["iterations"]) == 3


def test_convergence_and_json_are_safe(tmp_path: Path) -> None:
    recs = [
        {"iteration": 1, "residual": np.float32(2.5)},
        {"iteration": 2, "residual": float("nan")},
    ]
    out = write_convergence(tmp_path / "convergence.json", recs, iterations=2)
    data = json.loads(out.read_text())
    assert data["records"][0]["residual"] == 2.5 and data["records"][1]["residual"] is None
    assert data["iterations"] == 2
    p = write_json(tmp_path / "x.json", {"a": np.arange(3)})
    assert json.loads(p.read_text()) == {"a": [0, 1, 2]}


def _glb_json(path: Path) -> dict:
    blob = path.read_bytes()
    magic, _version, _length = struct.unpack("<4sII", blob[:12])
    assert magic == b"glTF"
    chunk_len, chunk_type = struct.unpack("<I4s", blob[12:20])
    assert chunk_type == b"JSON"
    return json.loads(blob[20 : 20 + chunk_len])


def test_mesh_glb_nodes_extras_and_metres(tmp_path: Path) -> None:
    import trimesh

    cube = trimesh.creation.box(extents=(2.0, 2.0, 2.0))  # 8 mm^3 in geometry units
    tri2d = MeshPart(
        "label_2",
        np.array([[0, 0], [10, 0], [0, 10]], float),
        np.array([[0, 1, 2]]),
        label=2,
        attenuation=0.7,
    )
    parts = [MeshPart("label_1", cube.vertices, cube.faces, label=1, attenuation=0.3), tri2d]
    out = write_mesh_glb(tmp_path / "mesh.glb", parts, units="mm")
    doc = _glb_json(out)
    nodes = {n["name"]: n for n in doc["nodes"] if "name" in n}
    assert {"label_1", "label_2"} <= set(nodes)
    assert nodes["label_1"]["extras"]["label"] == 1
    assert nodes["label_1"]["extras"]["volume"] == pytest.approx(8.0)
    assert nodes["label_2"]["extras"]["volume"] == pytest.approx(50.0)  # area of the 2D triangle
    assert nodes["label_2"]["extras"]["units"] == "mm"
    scene = trimesh.load(out, force="scene")
    bounds = scene.geometry["label_1"].bounds
    np.testing.assert_allclose(bounds[1] - bounds[0], [2e-3] * 3)  # metres
    flat = scene.geometry["label_2"].vertices
    assert np.all(flat[:, 2] == 0) and flat[:, 0].max() == pytest.approx(0.01)
    # readers take a mesh's extras.units as its coordinate unit: the meshes say metres
    assert scene.units in ("m", "meters")
    in_metres = scene.convert_units("m").geometry["label_1"].bounds
    np.testing.assert_allclose(in_metres[1] - in_metres[0], [2e-3] * 3)
    mesh_extras = {m["name"]: m["extras"] for m in doc["meshes"]}
    assert (
        mesh_extras["label_1"]["geometry_units"] == "mm" and "units" not in mesh_extras["label_1"]
    )


def test_mesh_units_and_bad_parts(tmp_path: Path) -> None:
    assert metres_per_unit("um") == 1e-6 and metres_per_unit("CM") == 1e-2
    with pytest.raises(ValueError, match="unit"):
        metres_per_unit("furlong")
    with pytest.raises(ValueError, match="faces"):
        write_mesh_glb(
            tmp_path / "m.glb", [MeshPart("a", np.zeros((3, 3)), np.array([[0, 1, 5]]), 1, 1.0)]
        )
    with pytest.raises(ValueError):
        write_mesh_glb(tmp_path / "m.glb", [])


@pytest.mark.parametrize("umask,mode", [(0o022, 0o644), (0o027, 0o640)], ids=["022", "027"])
def test_written_files_get_the_mode_of_a_new_file(tmp_path: Path, umask: int, mode: int) -> None:
    old = os.umask(umask)
    try:
        out = write_volume(tmp_path / "volume.h5", np.ones((4, 4)), GEO, "fbp", "1", {})
        again = write_volume(out, np.zeros((4, 4)), GEO, "fbp", "1", {})  # replacing keeps it
        js = write_json(tmp_path / "x.json", {"a": 1})
    finally:
        os.umask(old)
    assert stat.S_IMODE(again.stat().st_mode) == mode
    assert stat.S_IMODE(js.stat().st_mode) == mode


def test_umask_is_read_without_proc(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from algorithms.io import _atomic

    monkeypatch.setattr(_atomic, "PROC_STATUS", tmp_path / "missing")
    old = os.umask(0o077)
    try:
        assert _atomic.current_umask() == 0o077
        assert os.umask(0o077) == 0o077  # and left as it was
    finally:
        os.umask(old)
