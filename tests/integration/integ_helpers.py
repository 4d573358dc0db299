"""Helpers of the integration tests: reachability, child processes, polling."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

REPO = Path(__file__).parents[2]
PG_BASE = "postgresql+psycopg://{user}@127.0.0.1:5432/test"
REDIS_URL = "redis://127.0.0.1:6379/11"  # a database of its own, so FLUSHDB only touches ours


def reachable(port: int, host: str = "127.0.0.1") -> bool:
    try:
        with socket.create_connection((host, port), timeout=1):
            return True
    except OSError:
        return False


def need_server(name: str, port: int) -> None:
    if reachable(port):
        return
    message = f"{name} is not answering on 127.0.0.1:{port} (scripts/services.sh starts it)"
    if os.environ.get("CI"):
        pytest.fail(message)
    pytest.skip(message)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class Proc:
    """A child process with its log file, stopped by pid only (never by name)."""

    def __init__(self, args: list[str], env: dict[str, str], log: Path) -> None:
        self.args, self.env, self.log = args, env, log
        self.popen: subprocess.Popen[bytes] | None = None

    def start(self) -> Proc:
        out = open(self.log, "ab")  # noqa: SIM115 - lives as long as the process
        self.popen = subprocess.Popen(
            self.args,
            env=self.env,
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=REPO,
            start_new_session=True,
        )
        return self

    @property
    def pid(self) -> int:
        assert self.popen is not None
        return self.popen.pid

    def kill_group(self, sig: int = signal.SIGKILL) -> None:
        """Signal the process and its children (its own session), then reap it."""
        if self.popen is None or self.popen.poll() is not None:
            return
        try:
            os.killpg(self.popen.pid, sig)
        except ProcessLookupError:
            pass
        try:
            self.popen.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(self.popen.pid, signal.SIGKILL)
            self.popen.wait(timeout=10)

    def stop(self) -> None:
        self.kill_group(signal.SIGTERM)


def service_env(
    data_dir: Path, database_url: str, broker_url: str | None, **extra: Any
) -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        TOMOSEG_DATA_DIR=str(data_dir),
        TOMOSEG_DATABASE_URL=database_url,
        TOMOSEG_DIAGNOSTICS="1",
        TOMOSEG_LEASE_SECONDS="3",
        TOMOSEG_PROGRESS_INTERVAL_S="0",
        OMP_NUM_THREADS="1",
        PYTHONUNBUFFERED="1",
    )
    if broker_url:
        env["TOMOSEG_BROKER_URL"] = broker_url
    else:
        env.pop("TOMOSEG_BROKER_URL", None)
    env.update({k: str(v) for k, v in extra.items()})
    return env


def start_api(env: dict[str, str], port: int, log: Path) -> Proc:
    proc = Proc(
        [
            sys.executable,
            "-m",
            "service.cli",
            "serve",
            "--port",
            str(port),
            "--log-level",
            "warning",
        ],
        env,
        log,
    ).start()
    wait_ready(f"http://127.0.0.1:{port}", proc)
    return proc


def start_worker(env: dict[str, str], name: str, log: Path) -> Proc:
    return Proc(
        [
            sys.executable,
            "-m",
            "service.cli",
            "worker",
            "--concurrency",
            "1",
            "--name",
            f"{name}@%h",
            "--log-level",
            "warning",
        ],
        env,
        log,
    ).start()


def wait_ready(base: str, proc: Proc | None = None, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.popen is not None and proc.popen.poll() is not None:
            raise RuntimeError(
                f"process exited with {proc.popen.returncode}; see {proc.log}:\n{proc.log.read_text()[-3000:]}"
            )
        try:
            if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{base} not ready after {timeout} s")


def wait_job(
    base: str, job_id: str, states: tuple[str, ...], timeout: float = 60.0
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        job = httpx.get(f"{base}/v1/jobs/{job_id}", timeout=5).json()
        if job["state"] in states:
            return job
        if time.monotonic() > deadline:
            raise AssertionError(f"job {job_id} still {job['state']} after {timeout} s: {job}")
        time.sleep(0.1)
