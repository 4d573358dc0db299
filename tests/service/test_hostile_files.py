"""Files crafted to escape the allowed roots, crash or exhaust the server: refused with a clear 4xx."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from fastapi.testclient import TestClient
from svc_helpers import (
    assert_nothing_stored,
    assert_problem,
    geometry_2d,
    submit_job,
    upload,
    wait_state,
    write_dx,
)

from workers.settings import Settings


def _register(client: TestClient, path: Path, geometry: Any = None) -> Any:
    body: dict[str, Any] = {"path": str(path)}
    if geometry is not None:
        body["geometry"] = geometry
    return client.post("/v1/datasets", json=body)


def _linking(path: Path, target_name: str, theta_from: Path) -> Path:
    """A Data Exchange stub whose /exchange/data is an external link named ``target_name``."""
    with h5py.File(theta_from, "r") as src:
        theta = src["exchange/theta"][()]
    with h5py.File(path, "w") as fh:
        fh["exchange/theta"] = theta
        fh["exchange/data"] = h5py.ExternalLink(target_name, "/exchange/data")
    return path


@pytest.fixture
def shared(tmp_path: Path) -> Path:
    folder = tmp_path / "shared"
    folder.mkdir()
    return folder


def test_relative_links_are_followed_only_to_the_file_they_name(
    client: TestClient, shared: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """HDF5 tries a relative name in the working directory before the file's folder: a link
    that would open another file there is refused; a master file linking to its data file in
    its own folder (the Eiger habit) is accepted and reconstructs."""
    frames = write_dx(shared / "data_000001.h5")
    master = _linking(shared / "master.h5", "data_000001.h5", frames)
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    response = _register(client, master)
    assert response.status_code == 201, response.text
    job = wait_state(
        client, submit_job(client, response.json()["id"], "fbp")["id"], ("succeeded", "failed")
    )
    assert job["state"] == "succeeded", job.get("error")
    write_dx(elsewhere / "data_000001.h5", seed=5)  # a same-named file where HDF5 looks first
    assert_problem(_register(client, master), 403, "may resolve to")
    escaping = _linking(shared / "up.h5", "../outside.h5", frames)
    write_dx(tmp_path / "outside.h5")
    assert_problem(_register(client, escaping), 403, "outside the allowed roots")


def test_links_to_missing_files_and_chains_out_of_the_roots_are_refused(
    client: TestClient, shared: Path, tmp_path: Path
) -> None:
    frames = write_dx(shared / "frames.h5")
    missing = _linking(shared / "missing.h5", str(shared / "gone" / "secret.h5"), frames)
    assert_problem(_register(client, missing), 403, "not an existing regular file")
    secret = write_dx(tmp_path / "secret.h5")
    middle = _linking(shared / "middle.h5", str(secret), frames)
    first = _linking(shared / "first.h5", str(middle), frames)
    assert_problem(_register(client, first), 403, "outside the allowed roots")


def test_relative_external_storage_is_refused(
    client: TestClient, shared: Path, tmp_path: Path
) -> None:
    raw = np.arange(8 * 16, dtype=np.float32).reshape(8, 1, 16) / 100
    raw.tofile(shared / "frames.raw")
    path = shared / "ext.h5"
    with h5py.File(path, "w") as fh:
        fh["exchange/theta"] = np.linspace(0, 180, 8, endpoint=False)
        fh.create_dataset(
            "exchange/data",
            shape=raw.shape,
            dtype=np.float32,
            external=[("frames.raw", 0, raw.nbytes)],
        )
    assert_problem(_register(client, path), 403, "working directory")


def test_a_virtual_dataset_mapping_itself_is_422_not_a_crash(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    path = tmp_path / "self.h5"
    with h5py.File(path, "w") as fh:
        fh["exchange/theta"] = np.linspace(0, 180, 8, endpoint=False)
        layout = h5py.VirtualLayout(shape=(8, 1, 16), dtype=np.float32)
        layout[...] = h5py.VirtualSource(".", "exchange/data", shape=(8, 1, 16))
        fh.create_virtual_dataset("exchange/data", layout)
    assert_problem(upload(client, path), 422, "itself virtual")
    assert_nothing_stored(client, settings)
    assert client.get("/healthz").status_code == 200
    from service.cli import main  # the command line reads it through the same reader

    assert main(["reconstruct", str(path), "-a", "fbp", "-q", "-o", str(tmp_path / "o")]) == 2


def test_declared_giant_lists_and_flat_stacks_are_refused_before_reading(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    """A few kB that declare 2^27 angles or 2^22 flat frames (all fill value) are refused by
    their declared size, not read into memory first."""
    theta_bomb = write_dx(tmp_path / "theta.h5", theta=False)
    with h5py.File(theta_bomb, "a") as fh:
        fh.create_dataset("exchange/theta", shape=(2**27,), dtype=np.float64, chunks=(2**16,))
    assert_problem(upload(client, theta_bomb), 422, "at most 1000000")
    flats_bomb = write_dx(tmp_path / "flats.h5")
    with h5py.File(flats_bomb, "a") as fh:
        for name in ("data_white", "data_dark"):
            fh.create_dataset(
                f"exchange/{name}", shape=(2**22, 1, 16), dtype=np.uint16, chunks=(4096, 1, 16)
            )
    assert_problem(upload(client, flats_bomb), 422, "exceeds the limits")
    assert_nothing_stored(client, settings)


def test_a_huge_single_projection_is_scanned_in_bounded_blocks() -> None:
    from algorithms.io.blocks import first_non_finite, iter_blocks

    data = np.zeros((2, 64, 1000), dtype=np.float32)
    data[1, 50, 7] = np.nan
    blocks = list(iter_blocks(data, max_elements=5000))
    assert max(block.size for _, _, block in blocks) <= 5000
    assert sum(block.size for _, _, block in blocks) == data.size
    assert first_non_finite(data) == [1, 50, 7]


def test_a_registered_npy_reads_its_geometry_only_from_a_plain_file_inside_the_roots(
    client: TestClient, shared: Path, tmp_path: Path
) -> None:
    np.save(shared / "fifo.npy", np.zeros((8, 16), dtype=np.float32))
    os.mkfifo(shared / "fifo.json")  # would block a server thread for ever if opened
    assert_problem(_register(client, shared / "fifo.npy"), 422, "regular JSON file")
    np.save(shared / "out.npy", np.zeros((8, 16), dtype=np.float32))
    (tmp_path / "secret.json").write_text(json.dumps({"db_password": "x"}))
    os.symlink(tmp_path / "secret.json", shared / "out.json")
    body = assert_problem(_register(client, shared / "out.npy"), 403, "outside the allowed roots")
    assert "db_password" not in json.dumps(body)


def test_a_registered_file_swapped_or_rewritten_after_registration_fails_its_job(
    client: TestClient, shared: Path, tmp_path: Path
) -> None:
    path = write_dx(shared / "scan.h5")
    swapped = _register(client, path).json()
    other = write_dx(tmp_path / "victim.h5", seed=3)  # same size, outside the roots
    path.unlink()
    os.symlink(other, path)
    job = wait_state(
        client, submit_job(client, swapped["id"], "fbp")["id"], ("succeeded", "failed")
    )
    assert job["state"] == "failed" and "replaced by a link" in job["error"]["message"]

    path2 = write_dx(shared / "scan2.h5")
    rewritten = _register(client, path2).json()
    before = path2.stat()
    with h5py.File(path2, "r+") as fh:
        fh["exchange/data"][...] *= 5  # in place: same size
    os.utime(path2, ns=(before.st_atime_ns, before.st_mtime_ns))  # and the mtime put back
    assert path2.stat().st_size == rewritten["size"]
    job = wait_state(
        client, submit_job(client, rewritten["id"], "fbp")["id"], ("succeeded", "failed")
    )
    assert (
        job["state"] == "failed" and "rewritten since it was registered" in job["error"]["message"]
    )


def test_malformed_files_are_4xx_not_500(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    empty = tmp_path / "empty.h5"
    with h5py.File(empty, "w") as fh:
        fh["exchange/data"] = h5py.Empty("f4")
    assert_problem(upload(client, empty), 422, "null")
    negative = tmp_path / "neg.npy"
    np.save(negative, np.zeros((16, 32), dtype=np.float32))
    negative.write_bytes(negative.read_bytes().replace(b"(16, 32)", b"(16,-32)"))
    assert_problem(upload(client, negative, geometry=geometry_2d()), 422)
    deep = "[" * 50_000 + "]" * 50_000
    response = client.post(
        "/v1/datasets",
        files={"file": ("a.h5", write_dx(tmp_path / "a.h5").read_bytes(), "application/x-hdf5")},
        data={"geometry": deep},
    )
    assert_problem(response, 422, "nested too deeply")
    strings = write_dx(tmp_path / "strings.h5")
    with h5py.File(strings, "a") as fh:
        fh["exchange/data_white"] = np.array([[["a"] * 16]], dtype="S1")
        fh["exchange/data_dark"] = np.zeros((1, 1, 16), dtype=np.float32)
    assert_problem(upload(client, strings), 422, "must hold numbers")
    assert_nothing_stored(client, settings)


def test_flats_nowhere_above_darks_are_refused(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    path = tmp_path / "raw.h5"
    with h5py.File(path, "w") as fh:
        fh["exchange/data"] = np.full((8, 1, 16), 100, dtype=np.uint16)
        fh["exchange/data_white"] = np.full((2, 1, 16), 50, dtype=np.uint16)
        fh["exchange/data_dark"] = np.full((2, 1, 16), 50, dtype=np.uint16)
        fh["exchange/theta"] = np.linspace(0, 180, 8, endpoint=False)
    assert_problem(upload(client, path), 422, "nowhere above")
    assert_nothing_stored(client, settings)


def test_absurd_angles_and_grids_are_refused_at_upload(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    path = write_dx(tmp_path / "a.h5", theta=False)
    huge_angles = geometry_2d() | {"angles_deg": {"start": 0, "stop": 1e308, "count": 8}}
    assert_problem(upload(client, path, geometry=huge_angles), 422, "degrees")
    huge_grid = geometry_2d() | {"volume": {"shape": [65536, 65536], "voxel_size": 1.0}}
    assert_problem(upload(client, path, geometry=huge_grid), 422, "voxels")
    assert_nothing_stored(client, settings)


def test_a_corrupt_chunk_in_integer_data_is_found_at_upload(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    path = tmp_path / "counts.h5"
    with h5py.File(path, "w") as fh:
        fh.create_dataset(
            "exchange/data",
            data=np.arange(8 * 16, dtype=np.int32).reshape(8, 1, 16),
            chunks=(1, 1, 16),
            fletcher32=True,
        )
        fh["exchange/theta"] = np.linspace(0, 180, 8, endpoint=False)
        offset = fh["exchange/data"].id.get_chunk_info(3).byte_offset
    raw = bytearray(path.read_bytes())
    raw[offset + 5] ^= 0xFF
    path.write_bytes(bytes(raw))
    assert_problem(upload(client, path, geometry=geometry_2d()), 422)
    assert_nothing_stored(client, settings)


def test_a_library_file_swapped_for_a_link_after_submission_fails_at_run_time(
    settings: Settings, shared: Path, tmp_path: Path
) -> None:
    from workers.tasks import _check_server_paths

    library = shared / "lib.json"
    library.write_text("{}")
    _check_server_paths({"library": str(library)}, settings)  # as submitted: fine
    (tmp_path / "other.json").write_text("{}")
    library.unlink()
    os.symlink(tmp_path / "other.json", library)
    with pytest.raises(ValueError, match="outside the allowed roots"):
        _check_server_paths({"library": str(library)}, settings)


def test_a_full_disk_is_507_and_leaves_nothing_stored(
    settings: Settings, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno
    import sqlite3

    from sqlalchemy.exc import OperationalError

    from service.main import create_app
    from workers.store import Store

    client = TestClient(create_app(settings), raise_server_exceptions=False)

    def full(*_: Any, **__: Any) -> None:
        raise OperationalError("INSERT", {}, sqlite3.OperationalError("database or disk is full"))

    monkeypatch.setattr(Store, "add_dataset", full)
    response = upload(client, write_dx(tmp_path / "a.h5"))
    body = assert_problem(response, 507, "storage is full")
    assert response.headers["connection"] == "close" and "retry" in body["detail"]
    assert list((settings.data_dir / "datasets").iterdir()) == []

    def no_space(*_: Any, **__: Any) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Store, "add_dataset", no_space)
    assert_problem(upload(client, write_dx(tmp_path / "b.h5")), 507)
    assert list((settings.data_dir / "datasets").iterdir()) == []
