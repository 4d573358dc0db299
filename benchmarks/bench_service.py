"""Service performance: submit -> running latency, GET latency under load, upload throughput, slab scale-out.

Run from the repository root: ``python -m benchmarks.bench_service [--quick]``. Needs Redis on
127.0.0.1:6379 for the Celery rows (skipped with a note otherwise). Prints a table and writes
``benchmarks/results/service.json``. Times are medians; ratios are to baselines measured in the
same run (the machine is shared and noisy):

1. submit -> running: POST /v1/jobs until the job's ``started`` time, local executor and Celery;
   baseline: the median round trip of GET /healthz on the same server.
2. GET /v1/jobs/{id} at 200 requests/s from a second process: p50 / p99 latency. Open loop from
   an asyncio process with keep-alive sockets and pre-built requests (an 8-thread httpx client
   spent more CPU than the server on the 2 cores and its own GIL waits showed up as the p99).
3. upload: a Data Exchange file of 2 GB (256 MB with --quick) as multipart and as a raw body;
   throughput (median of 3 interleaved runs each) and the server's resident memory growth;
   baseline: copying the file on local disk (median of 3).
4. scale-out: a parallel3d SIRT job split into slabs, run by 1 and by 2 Celery workers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from benchmarks.paths import results_path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "service.json"
REDIS = "redis://127.0.0.1:6379/12"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def redis_up() -> bool:
    try:
        with socket.create_connection(("127.0.0.1", 6379), timeout=1):
            return True
    except OSError:
        return False


class Stack:
    """``tomoseg serve`` (+ optional Celery workers) in child processes, stopped by pid."""

    def __init__(self, root: Path, broker: bool, workers: int = 0, **env: str) -> None:
        self.root, self.port = root, free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.env = dict(
            os.environ,
            TOMOSEG_DATA_DIR=str(root / "data"),
            TOMOSEG_DIAGNOSTICS="1",
            TOMOSEG_PROGRESS_INTERVAL_S="0.25",
            OMP_NUM_THREADS="1",
            PYTHONUNBUFFERED="1",
            TOMOSEG_MAX_UPLOAD_BYTES=str(8 << 30),
            TOMOSEG_MAX_ARRAY_ELEMENTS=str(4 << 30),
            **env,
        )
        self.env["TOMOSEG_DATABASE_URL"] = f"sqlite:///{root / 'store.db'}"
        if broker:
            self.env["TOMOSEG_BROKER_URL"] = REDIS
        else:
            self.env.pop("TOMOSEG_BROKER_URL", None)
        self.procs: list[subprocess.Popen[bytes]] = []
        root.mkdir(parents=True, exist_ok=True)
        self.log = open(root / "stack.log", "ab")  # noqa: SIM115 - closed in stop()
        self.api = self._spawn(["serve", "--port", str(self.port), "--log-level", "warning"])
        for i in range(workers):
            self._spawn(
                ["worker", "--concurrency", "1", "--name", f"bench{i}@%h", "--log-level", "warning"]
            )
        self._wait_ready()
        if workers:
            self._wait_workers(workers)

    def _spawn(self, args: list[str]) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", *args],
            env=self.env,
            cwd=REPO,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.procs.append(proc)
        return proc

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.base}/readyz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError("the server did not become ready")

    def _wait_workers(self, count: int) -> None:
        from workers.celery_app import make_celery
        from workers.settings import Settings

        app = make_celery(Settings(broker_url=REDIS, _env_file=None))  # type: ignore[call-arg]
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            if len(app.control.ping(timeout=1.0) or []) >= count:
                return
        raise TimeoutError("workers did not answer")

    def stop(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        self.log.close()


def write_dx(path: Path, shape: tuple[int, int, int]) -> Path:
    import h5py

    with h5py.File(path, "w") as fh:
        dset = fh.create_dataset("exchange/data", shape=shape, dtype="f4")
        block = np.random.default_rng(0).random((1, *shape[1:]), dtype=np.float32)
        for i in range(shape[0]):
            dset[i] = block[0]
        fh["exchange/theta"] = np.linspace(0, 180, shape[0], endpoint=False)
    return path


def upload(base: str, path: Path) -> str:
    with open(path, "rb") as fh:
        response = httpx.post(f"{base}/v1/datasets", files={"file": (path.name, fh)}, timeout=600)
    response.raise_for_status()
    return response.json()["id"]


def wait_final(base: str, job_id: str, timeout: float = 600) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = httpx.get(f"{base}/v1/jobs/{job_id}", timeout=10).json()
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.02)
    raise TimeoutError(job_id)


def iso(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def bench_latency(stack: Stack, dataset_id: str, jobs: int) -> dict[str, Any]:
    with httpx.Client(base_url=stack.base, timeout=30) as client:
        health = []
        for _ in range(50):
            t0 = time.perf_counter()
            client.get("/healthz")
            health.append(time.perf_counter() - t0)
        body = {
            "dataset_id": dataset_id,
            "algorithm": "sleep",
            "params": {"iterations": 1, "seconds_per_iteration": 0},
        }
        wait_final(stack.base, client.post("/v1/jobs", json=body).json()["id"])  # warm the worker
        latencies, posts = [], []
        for _ in range(jobs):
            t_submit = time.time()
            t0 = time.perf_counter()
            job = client.post("/v1/jobs", json=body).json()
            posts.append(time.perf_counter() - t0)
            done = wait_final(stack.base, job["id"])
            latencies.append(iso(done["started"]) - t_submit)
    return {
        "submit_to_running_ms": 1e3 * statistics.median(latencies),
        "submit_to_running_p90_ms": 1e3 * float(np.percentile(latencies, 90)),
        "post_ms": 1e3 * statistics.median(posts),
        "healthz_ms": 1e3 * statistics.median(health),
        "ratio_to_healthz": statistics.median(latencies) / statistics.median(health),
    }


LOAD_SCRIPT = r"""
# Open loop, asyncio, raw keep-alive sockets, pre-built request bytes: the client adds ~50 us of
# Python per request instead of an httpx stack per thread, so the numbers are the server's.
# Request i is due at start + i / rate whatever the earlier ones took; its latency is counted from
# send (``lat``) and, stricter, from that due time (``late``: also charged any wait for a free
# connection and the generator's own wake-up delay).
import asyncio, json, sys, time
from urllib.parse import urlsplit
base, job, rate, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
n, conns = int(rate * seconds), 16
url = urlsplit(base)
req = f"GET /v1/jobs/{job} HTTP/1.1\r\nHost: {url.netloc}\r\nAccept: application/json\r\n\r\n".encode()

async def one(reader, writer):
    writer.write(req)
    head = await reader.readuntil(b"\r\n\r\n")
    status = int(head[9:12])
    length = 0
    for line in head.split(b"\r\n")[1:]:
        if line[:15].lower() == b"content-length:":
            length = int(line[15:])
    await reader.readexactly(length)
    return status

async def main():
    pool = asyncio.Queue()
    for _ in range(conns):
        r, w = await asyncio.open_connection(url.hostname, url.port)
        assert await one(r, w) == 200
        pool.put_nowait((r, w))
    lat = [0.0] * n
    loop = asyncio.get_running_loop()
    late = [0.0] * n
    async def fire(i, due):
        conn = await pool.get()
        t0 = time.perf_counter()
        assert await one(*conn) == 200
        t1 = time.perf_counter()
        lat[i], late[i] = t1 - t0, t1 - due
        pool.put_nowait(conn)
    start = time.perf_counter() + 0.1
    tasks = []
    for i in range(n):
        due = start + i / rate
        delay = due - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(fire(i, due)))
    await asyncio.gather(*tasks)
    achieved = n / (time.perf_counter() - start)
    print(json.dumps({"lat": lat, "late": late, "achieved_rps": achieved}))

asyncio.run(main())
"""


def bench_get_load(stack: Stack, job_id: str, seconds: float) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, "-c", LOAD_SCRIPT, stack.base, job_id, "200", str(seconds)],
        capture_output=True,
        text=True,
        timeout=seconds * 10 + 60,
        check=True,
    )
    data = json.loads(out.stdout)
    lat = np.asarray(data["lat"])
    return {
        "requests": int(lat.size),
        "achieved_rps": data["achieved_rps"],
        "p50_ms": 1e3 * float(np.percentile(lat, 50)),
        "p99_ms": 1e3 * float(np.percentile(lat, 99)),
        "max_ms": 1e3 * float(lat.max()),
        "p99_from_schedule_ms": 1e3 * float(np.percentile(np.asarray(data["late"]), 99)),
        "client": "asyncio open loop, 16 keep-alive sockets, pre-built requests",
    }


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def _chunks(fh: Any, head: bytes = b"", tail: bytes = b"", size: int = 1 << 20) -> Any:
    if head:
        yield head
    while chunk := fh.read(size):
        yield chunk
    if tail:
        yield tail


UPLOAD_ROUNDS = 3


def _upload_once(stack: Stack, path: Path, mode: str) -> tuple[float, float]:
    """One timed upload: (seconds, peak resident growth of the server in MB); deletes it after."""
    size = path.stat().st_size
    base_rss = rss_kb(stack.api.pid)
    peak = [base_rss]
    stop = threading.Event()

    def watch(stop: threading.Event = stop, peak: list[int] = peak) -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], rss_kb(stack.api.pid))
            time.sleep(0.05)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    t0 = time.perf_counter()
    # The client streams the file in 1 MiB reads (httpx's own encoders read 64 KiB at a time,
    # which costs the client a core's worth of Python on this 2-core box); the body is a
    # plain multipart/form-data (as curl -F sends it) or the raw file, with Content-Length.
    with open(path, "rb") as fh:
        if mode == "multipart":
            boundary = os.urandom(16).hex()
            head = (
                f'--{boundary}\r\nContent-Disposition: form-data; name="file"; '
                f'filename="{path.name}"\r\nContent-Type: application/octet-stream\r\n\r\n'
            ).encode()
            tail = f"\r\n--{boundary}--\r\n".encode()
            response = httpx.post(
                f"{stack.base}/v1/datasets",
                content=_chunks(fh, head, tail),
                timeout=1200,
                headers={
                    "content-type": f"multipart/form-data; boundary={boundary}",
                    "content-length": str(len(head) + size + len(tail)),
                },
            )
        else:
            response = httpx.post(
                f"{stack.base}/v1/datasets",
                content=_chunks(fh),
                timeout=1200,
                headers={
                    "content-type": "application/x-hdf5",
                    "x-filename": path.name,
                    "content-length": str(size),
                },
            )
    elapsed = time.perf_counter() - t0
    stop.set()
    thread.join()
    response.raise_for_status()
    httpx.delete(f"{stack.base}/v1/datasets/{response.json()['id']}")
    return elapsed, (peak[0] - base_rss) / 1024


def bench_upload(stack: Stack, path: Path) -> list[dict[str, Any]]:
    """Each mode ``UPLOAD_ROUNDS`` times, interleaved, and the median; the disk copy likewise.

    Whatever writes first after the 2 GB test file was made runs at a fraction of the later
    speed on this VM (a plain 2 GB write of 1 MiB blocks: 384 MB/s the first time, 4.8 GB/s the
    next: the guest's fresh page-cache memory is slow on first touch). With one run per mode that
    penalty landed on the multipart row (first) and made it look 25 % slower than raw. Now the
    disk copies run first (their first run shows it in ``disk_copy_runs_mb_per_s``), the first
    upload is still slower and is reported (``first_mb_per_s``), and the medians of the
    interleaved uploads compare like with like.
    Each run starts after ``os.sync()`` (not timed) so no run pays another's writeback.
    """
    size = path.stat().st_size
    copies = []
    for _ in range(UPLOAD_ROUNDS):
        os.sync()
        t0 = time.perf_counter()
        shutil.copyfile(path, path.with_suffix(".copy"))
        copies.append(time.perf_counter() - t0)
        path.with_suffix(".copy").unlink()
    copy_s = statistics.median(copies)
    runs: dict[str, list[tuple[float, float]]] = {"multipart": [], "raw": []}
    for _ in range(UPLOAD_ROUNDS):
        for mode in runs:
            os.sync()
            runs[mode].append(_upload_once(stack, path, mode))
    rows = []
    for mode, timed in runs.items():
        elapsed = statistics.median(t for t, _ in timed)
        rows.append(
            {
                "mode": mode,
                "bytes": size,
                "seconds": elapsed,
                "mb_per_s": size / elapsed / 1e6,
                "runs_mb_per_s": [size / t / 1e6 for t, _ in timed],
                "first_mb_per_s": size / timed[0][0] / 1e6,
                "rss_growth_mb": max(g for _, g in timed),
                "disk_copy_mb_per_s": size / copy_s / 1e6,
                "disk_copy_runs_mb_per_s": [size / t / 1e6 for t in copies],
                "ratio_to_disk_copy": (size / elapsed) / (size / copy_s),
            }
        )
    return rows


def bench_scaleout(root: Path, size: int, iterations: int) -> list[dict[str, Any]]:

    subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "simulate",
            "shepp_logan_3d",
            "-o",
            str(root / "vol.h5"),
            "--size",
            str(size),
            "--angles",
            str(size),
        ],
        check=True,
        capture_output=True,
        cwd=REPO,
    )
    rows = []
    for workers in (1, 2):
        import redis

        redis.Redis.from_url(REDIS).flushdb()
        stack = Stack(
            root / f"scale{workers}", broker=True, workers=workers, TOMOSEG_SLAB_ROWS=str(size // 4)
        )
        try:
            ds = upload(stack.base, root / "vol.h5")
            times = []
            for run in range(4):  # run 0 warms the workers (torch import, first load): not timed
                t0 = time.perf_counter()
                job = httpx.post(
                    f"{stack.base}/v1/jobs",
                    json={
                        "dataset_id": ds,
                        "algorithm": "sirt",
                        "params": {"iterations": iterations},
                    },
                ).json()
                done = wait_final(stack.base, job["id"])
                assert done["state"] == "succeeded", done
                if run:
                    times.append(time.perf_counter() - t0)
            rows.append(
                {"workers": workers, "slabs": job["slabs"], "seconds": statistics.median(times)}
            )
        finally:
            stack.stop()
    for row in rows:
        row["speedup"] = rows[0]["seconds"] / row["seconds"]
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    out = results_path(RESULTS, RESULTS, args.quick)
    jobs = 10 if args.quick else 30
    upload_gb = 0.25 if args.quick else 2.0
    root = Path(tempfile.mkdtemp(prefix="bench-service-"))
    result: dict[str, Any] = {
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "quick": args.quick,
    }
    try:
        small = write_dx(root / "small.h5", (8, 1, 16))
        local = Stack(root / "local", broker=False)
        try:
            ds = upload(local.base, small)
            result["latency_local"] = bench_latency(local, ds, jobs)
            job = httpx.post(
                f"{local.base}/v1/jobs",
                json={
                    "dataset_id": ds,
                    "algorithm": "sleep",
                    "params": {"seconds_per_iteration": 0},
                },
            ).json()
            wait_final(local.base, job["id"])
            result["get_load"] = bench_get_load(local, job["id"], 3.0 if args.quick else 10.0)
            rows_per_proj = 1024
            n_proj = max(1, int(upload_gb * 1e9 / (rows_per_proj * 512 * 4)))
            big = write_dx(root / "big.h5", (n_proj, rows_per_proj, 512))
            result["upload"] = bench_upload(local, big)
            print(
                json.dumps({k: result[k] for k in ("latency_local", "get_load", "upload")}),
                flush=True,
            )
            big.unlink()
        finally:
            local.stop()
        if redis_up():
            import redis

            redis.Redis.from_url(REDIS).flushdb()
            celery = Stack(root / "celery", broker=True, workers=1)
            try:
                ds = upload(celery.base, small)
                result["latency_celery"] = bench_latency(celery, ds, jobs)
            finally:
                celery.stop()
            size, iters = (32, 10) if args.quick else (64, 30)
            result["scaleout"] = bench_scaleout(root, size, iters)
            result["scaleout_problem"] = {
                "phantom": "shepp_logan_3d",
                "size": size,
                "algorithm": "sirt",
                "iterations": iters,
            }
        else:
            result["note"] = "Redis not reachable: Celery rows skipped"
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print_table(result)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {out}")


def print_table(r: dict[str, Any]) -> None:
    print(f"{'measure':48s} {'value':>12s}  {'target':>10s}  baseline / ratio")
    for key, label in (("latency_local", "local"), ("latency_celery", "celery")):
        if key in r:
            x = r[key]
            print(
                f"{'submit -> running, median (' + label + ')':48s} {x['submit_to_running_ms']:10.1f}ms  {'<= 100 ms':>10s}  "
                f"healthz {x['healthz_ms']:.2f} ms, x{x['ratio_to_healthz']:.0f}; POST {x['post_ms']:.1f} ms; p90 {x['submit_to_running_p90_ms']:.1f} ms"
            )
    g = r["get_load"]
    print(
        f"{'GET /v1/jobs/{id} at 200 req/s, p99':48s} {g['p99_ms']:10.2f}ms  {'<= 10 ms':>10s}  p50 {g['p50_ms']:.2f} ms, {g['achieved_rps']:.0f} req/s achieved"
    )
    for u in r["upload"]:
        print(
            f"{'upload ' + str(round(u['bytes'] / 1e9, 2)) + ' GB (' + u['mode'] + ')':48s} {u['mb_per_s']:8.0f}MB/s  {'>= 300':>10s}  "
            f"disk copy {u['disk_copy_mb_per_s']:.0f} MB/s (x{u['ratio_to_disk_copy']:.2f}); RSS +{u['rss_growth_mb']:.0f} MB (< 200)"
        )
    for s in r.get("scaleout", []):
        print(
            f"{'slab SIRT, ' + str(s['workers']) + ' worker(s), ' + str(s['slabs']) + ' slabs':48s} {s['seconds']:11.2f}s  {'':>10s}  speed-up x{s['speedup']:.2f}"
        )


if __name__ == "__main__":
    main()
