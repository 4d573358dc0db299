"""A real ``tomoseg serve`` (embedded executor, SQLite): simulate -> submit FBP -> volume.h5, slabs, tus resume."""

from __future__ import annotations

import base64
import json
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from integ_helpers import REPO, Proc, free_port, service_env, start_api

from service.client import Client

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def tomoseg(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    root = tmp_path_factory.mktemp("serve")
    env = service_env(
        root / "data",
        f"sqlite:///{root / 'store.db'}",
        None,
        TOMOSEG_SLAB_ROWS="8",
        TOMOSEG_LOCAL_WORKERS="2",
    )
    port = free_port()
    proc: Proc = start_api(env, port, root / "serve.log")
    try:
        yield f"http://127.0.0.1:{port}", root
    finally:
        proc.stop()


def test_submit_fbp_with_wait_downloads_volume(server: tuple[str, Path]) -> None:
    base, root = server
    data = root / "sl.h5"
    sim = tomoseg("simulate", "shepp_logan", "-o", str(data), "--size", "32", "--angles", "24")
    assert sim.returncode == 0, sim.stderr
    out = root / "out"
    run = tomoseg(
        "submit", str(data), "--algorithm", "fbp", "--server", base, "--wait", "-o", str(out)
    )
    assert run.returncode == 0, run.stderr
    assert "volume.h5" in run.stdout and f"{base}/v1/jobs/" in run.stdout
    with h5py.File(out / "volume.h5") as fh:
        volume = fh["volume"][()]
        attrs = {**fh.attrs, **fh["volume"].attrs}
        assert attrs["algorithm"] == "fbp"
    with h5py.File(root / "sl.truth.h5") as fh:
        truth = fh["volume"][()]
    assert volume.shape == truth.shape == (32, 32) and np.isfinite(volume).all()
    assert np.corrcoef(volume.ravel(), truth.ravel())[0, 1] > 0.8
    with Client(base) as client:
        before = len(client.datasets())
    bad = tomoseg(
        "submit", str(data), "--algorithm", "fbp", "--param", "no_such=1", "--server", base
    )
    assert bad.returncode == 2 and "no_such" in bad.stderr
    with Client(base) as client:
        assert len(client.datasets()) == before  # the refused job's upload was removed
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["state"] == "succeeded" and {a["name"] for a in summary["artifacts"]} >= {
        "volume.h5"
    }


def test_parallel3d_fbp_split_in_slabs_matches_one_piece(server: tuple[str, Path]) -> None:
    base, root = server
    data = root / "sl3.h5"
    sim = tomoseg("simulate", "shepp_logan_3d", "-o", str(data), "--size", "16", "--angles", "16")
    assert sim.returncode == 0, sim.stderr
    with Client(base) as client:
        ds = client.upload(data)
        job = client.submit(ds["id"], "fbp")
        assert job["slabs"] == 2
        done = client.wait(job["id"], timeout=120, poll=0.2)
        assert done["state"] == "succeeded", done
        assert done["summary"]["algorithm"] == "fbp" and done["summary"]["slabs"] == 2
        assert done["summary"]["shape"] == [16, 16, 16] and "center_offset_used" in done["summary"]
        client.download(job["id"], "volume.h5", root / "slabbed.h5")
    from workers.params.classic import ENTRIES
    from workers.pipelines.context import JobContext

    entry = next(e for e in ENTRIES if e.name == "fbp")
    from workers.catalog import load_pipeline

    load_pipeline(entry)(JobContext(dataset_path=data, outdir=root / "whole"), entry.params())
    with h5py.File(root / "slabbed.h5") as a, h5py.File(root / "whole" / "volume.h5") as b:
        slabbed, whole = a["volume"][()], b["volume"][()]
        # The assembled file describes the whole volume, as the one-piece run does.
        for key in ("geometry", "rows"):
            assert json.loads(a.attrs[key]) == json.loads(b.attrs[key]), key
        np.testing.assert_array_equal(a.attrs["voxel_size"], b.attrs["voxel_size"])
    assert slabbed.shape == whole.shape == (16, 16, 16)
    np.testing.assert_allclose(slabbed, whole, atol=1e-5 * float(np.abs(whole).max()))


def test_tus_upload_cut_mid_body_resumes(server: tuple[str, Path]) -> None:
    base, root = server
    path = root / "scan.h5"
    rng = np.random.default_rng(3)
    with h5py.File(path, "w") as fh:
        fh["exchange/data"] = rng.random((16, 1, 4096), dtype=np.float32)
        fh["exchange/theta"] = np.linspace(0, 180, 16, endpoint=False)
    raw = path.read_bytes()
    with Client(base) as client:
        created = client.http.post(
            "/v1/uploads",
            headers={
                "Tus-Resumable": "1.0.0",
                "Upload-Length": str(len(raw)),
                "Upload-Metadata": "filename " + base64.b64encode(b"scan.h5").decode(),
            },
        )
        url = created.headers["location"]
        # A raw socket announces the whole body, sends 40 % of it and drops the connection.
        cut = int(len(raw) * 0.4)
        host, port = base.removeprefix("http://").split(":")
        with socket.create_connection((host, int(port))) as sock:
            head = (
                f"PATCH {url} HTTP/1.1\r\nHost: {host}\r\nTus-Resumable: 1.0.0\r\nUpload-Offset: 0\r\n"
                f"Content-Type: application/offset+octet-stream\r\nContent-Length: {len(raw)}\r\n\r\n"
            )
            sock.sendall(head.encode() + raw[:cut])
        offset = _wait_offset(client, url, cut)
        assert 0 < offset <= cut
        ds: dict[str, Any] = client.upload_resumable(path, upload_url=url)
    import hashlib

    assert ds["sha256"] == hashlib.sha256(raw).hexdigest()


def _wait_offset(client: Client, url: str, expected: int) -> int:
    import time

    deadline = time.monotonic() + 10
    offset = 0
    while time.monotonic() < deadline:
        offset = int(
            client.http.head(url, headers={"Tus-Resumable": "1.0.0"}).headers["upload-offset"]
        )
        if offset >= expected:
            break
        time.sleep(0.1)
    return offset


def test_sigkilled_server_runs_its_job_once_after_restart(tmp_path: Path) -> None:
    """SIGKILL of the API process alone: its pool process exits, the restarted server re-runs the
    job once its lease lapses, and no two runs of the job ever overlap."""
    import os
    import signal
    import time

    env = service_env(tmp_path / "data", f"sqlite:///{tmp_path / 'store.db'}", None)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    first = start_api(env, port, tmp_path / "serve1.log")
    try:
        with Client(base) as client:
            ds = client.upload(write_scan(tmp_path / "scan.h5"))
            params = {"iterations": 12, "seconds_per_iteration": 0.25}
            job = client.submit(ds["id"], "sleep", params)
            deadline = time.monotonic() + 60
            while client.job(job["id"])["progress"].get("fraction", 0) < 0.2:
                assert time.monotonic() < deadline, "the job never got going"
                time.sleep(0.1)
            owner_pid = _lease_pid(tmp_path / "store.db", job["id"])
        os.kill(first.pid, signal.SIGKILL)  # the server only, not its process group
        first.popen.wait(timeout=10)  # type: ignore[union-attr]
        deadline = time.monotonic() + 10
        while _alive(owner_pid):
            assert time.monotonic() < deadline, "the orphaned pool process kept running"
            time.sleep(0.1)
    finally:
        first.kill_group()
    second = start_api(env, port, tmp_path / "serve2.log")
    try:
        with Client(base) as client:
            done = client.wait(job["id"], timeout=90, poll=0.2)
            assert done["state"] == "succeeded", done
            assert done["attempts"] == 2
            events = client.http.get(f"/v1/jobs/{job['id']}/events")
        fractions = [
            json.loads(line[5:])["fraction"]
            for line in events.text.splitlines()
            if line.startswith("data:") and '"fraction"' in line
        ]
        restart = next(i for i, f in enumerate(fractions) if f < max(fractions[: i + 1]))
        # After the re-run started, progress only grows: one run at a time.
        assert fractions[restart:] == sorted(fractions[restart:])
    finally:
        second.stop()


def write_scan(path: Path) -> Path:
    with h5py.File(path, "w") as fh:
        fh["exchange/data"] = np.random.default_rng(0).random((8, 1, 16), dtype=np.float32)
        fh["exchange/theta"] = np.linspace(0, 180, 8, endpoint=False)
    return path


def _lease_pid(db: Path, job_id: str) -> int:
    import sqlite3

    with sqlite3.connect(db) as conn:
        (owner,) = conn.execute("select lease_owner from jobs where id = ?", (job_id,)).fetchone()
    return int(owner.split(":")[1])


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_submit_npy_sends_the_geometry_beside_it(server: tuple[str, Path]) -> None:
    """``reconstruct`` reads X.json beside X.npy; ``submit`` sends it with the upload."""
    from algorithms.geometry_schema import geometry_to_json
    from algorithms.io.exchange import write_npy_with_geometry
    from algorithms.simulate import SimulationRequest, default_geometry, simulate

    base, root = server
    geometry = default_geometry("parallel2d", size=24, angles=16)
    sim = simulate("shepp_logan", SimulationRequest(geometry=geometry))
    npy, _ = write_npy_with_geometry(root / "scan.npy", sim.data, geometry_to_json(geometry))
    run = tomoseg("submit", str(npy), "--algorithm", "fbp", "--server", base, "--wait")
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout.strip().splitlines()[-1])["state"] == "succeeded"
