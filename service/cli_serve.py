"""``tomoseg serve``, ``tomoseg worker`` and ``tomoseg submit``."""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path
from typing import Any

GRACEFUL_SHUTDOWN_S = 5  # seconds a stop waits for open connections before closing them

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


def _settings(args: argparse.Namespace) -> Any:
    from pydantic import ValidationError
    from pydantic_settings import SettingsError

    from workers.settings import Settings

    overrides: dict[str, Any] = {}
    for key in ("host", "port", "data_dir", "broker_url", "database_url", "local_workers"):
        value = getattr(args, key, None)
        if value is not None:
            overrides[key] = value
    try:
        return Settings(**overrides)
    except SettingsError as exc:  # an environment value that is not even JSON
        match = re.search(r'field "(\w+)"', str(exc))
        name = f"TOMOSEG_{match.group(1).upper()}" if match else "a TOMOSEG_ variable"
        raise ValueError(f"bad setting {name}: not valid JSON") from None
    except ValidationError as exc:
        # one line naming the environment variable, not pydantic's multi-line report
        first = exc.errors()[0]
        field = str(first["loc"][0]) if first.get("loc") else "settings"
        # name the option when the value came from the command line, else the variable
        options = {
            "broker_url": "--broker",
            "database_url": "--database",
            "local_workers": "--workers",
        }
        option = options.get(field, f"--{field.replace('_', '-')}")
        origin = option if field in overrides else f"TOMOSEG_{field.upper()}"
        raise ValueError(
            f"bad setting {origin}: {first.get('msg')}"
            + (f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else "")
        ) from None


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service.main import create_app

    try:
        settings = _settings(args)
        app = create_app(settings)
    except ValueError as exc:
        print(f"tomoseg serve: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    problem = _cannot_listen(settings.host, settings.port)
    if problem:
        print(
            f"tomoseg serve: cannot listen on {settings.host}:{settings.port}: {problem}",
            file=sys.stderr,
        )
        return EXIT_FAILURE
    mode = (
        f"Celery via {settings.broker_url}"
        if settings.broker_url
        else f"embedded executor ({settings.local_workers} process)"
    )
    print(
        f"tomoseg serve on http://{settings.host}:{settings.port} ({mode}), data in {settings.data_dir.resolve()}",
        flush=True,
    )
    try:
        uvicorn.run(
            app,
            host=settings.host,
            port=settings.port,
            log_level=args.log_level,
            access_log=args.log_level == "debug",
            # open event streams or stalled uploads must not hold a stop (and the job pool)
            # for hours: after this many seconds uvicorn closes them and the lifespan shutdown
            # stops the pool and requeues its jobs
            timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
        )
    except SystemExit as exc:  # uvicorn exits 3 when it cannot start: one of our codes instead
        return EXIT_OK if exc.code in (None, 0) else EXIT_FAILURE
    return EXIT_OK


def _cannot_listen(host: str, port: int) -> str | None:
    """Why ``host:port`` cannot be bound now (e.g. address in use), or None; checked before the
    banner so that it never announces a server that does not start."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as exc:
        return str(exc)
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            probe.bind(address)
        except OSError as exc:
            return exc.strerror or str(exc)
    return None


def cmd_worker(args: argparse.Namespace) -> int:
    from workers.celery_app import make_celery

    try:
        settings = _settings(args)
        app = make_celery(settings)
    except ValueError as exc:
        print(f"tomoseg worker: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    argv = [
        "worker",
        "-Q",
        args.queues,
        "--concurrency",
        str(args.concurrency),
        "--loglevel",
        args.log_level.upper(),
        "--pool",
        args.pool,
    ]
    if args.name:
        argv += ["-n", args.name]
    app.worker_main(argv)
    return EXIT_OK


def _parse_param(text: str) -> tuple[str, Any]:
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise ValueError(f"--param needs key=value, got {text!r}")
    try:
        return key, json.loads(raw)
    except json.JSONDecodeError:
        return key, raw


def _submit_input_error(args: argparse.Namespace) -> str | None:
    """What makes the request unusable before anything is sent, or None."""
    if not args.file and not args.dataset:
        return "give FILE or --dataset ID"
    if args.file and not Path(args.file).is_file():
        return f"{args.file} does not exist or is not a file"
    from urllib.parse import urlsplit

    if (
        not str(args.server).startswith(("http://", "https://"))
        or not urlsplit(args.server).hostname
    ):
        return f"--server {args.server!r} must be an http:// or https:// URL with a host"
    if args.output and Path(args.output).exists() and not Path(args.output).is_dir():
        return f"-o {args.output} exists and is not a folder"
    if args.output and not args.wait:
        return "-o downloads the artifacts once the job is done: it needs --wait"
    return None


def _npy_side_geometry(file: str | None) -> Path | None:
    """A .npy file's geometry JSON beside it (X.json, else X.geometry.json), as ``reconstruct``
    reads it: sent with the upload, since the server never sees the side file."""
    if not file or not file.endswith(".npy"):
        return None
    path = Path(file)
    for side in (path.with_suffix(".json"), path.with_name(path.stem + ".geometry.json")):
        if side.is_file():
            return side
    return None


def cmd_submit(args: argparse.Namespace) -> int:
    import httpx

    from service.client import ApiError, Client

    def fail(message: str, code: int) -> int:
        print(f"tomoseg submit: {message}", file=sys.stderr)
        return code

    try:
        params = dict(_parse_param(p) for p in args.param or [])
        geometry_file = Path(args.geometry) if args.geometry else _npy_side_geometry(args.file)
        geometry = json.loads(geometry_file.read_text()) if geometry_file else None
    except (ValueError, OSError) as exc:
        return fail(str(exc), EXIT_BAD_INPUT)
    problem = _submit_input_error(args)
    if problem:
        return fail(problem, EXIT_BAD_INPUT)
    api_key = args.api_key or os.environ.get("TOMOSEG_API_KEY")
    base = args.server.rstrip("/")
    job: dict[str, Any] | None = None
    with Client(args.server, api_key=api_key) as client:
        try:
            if args.dataset:
                dataset = client.dataset(args.dataset)
            elif args.resumable:
                dataset = client.upload_resumable(args.file, geometry=geometry)
            else:
                dataset = client.upload(args.file, geometry=geometry)
            for note in dataset.get("warnings") or []:  # stored, but probably not what was meant
                print(f"tomoseg submit: warning: {note}", file=sys.stderr)
            try:
                job = client.submit(dataset["id"], args.algorithm, params)
            except ApiError:
                if not args.dataset:  # refused: do not leave the file just uploaded behind
                    client.delete_dataset(dataset["id"])
                raise
            print(f"job {job['id']} {job['state']} (dataset {dataset['id']})", file=sys.stderr)
            summary: dict[str, Any] = {"job": job["id"], "dataset": dataset["id"]}
            if not args.wait:
                print(
                    json.dumps(
                        summary | {"state": job["state"], "url": f"{base}/v1/jobs/{job['id']}"}
                    )
                )
                return EXIT_OK
            job = _wait_with_bar(client, job["id"])
            if job["state"] != "succeeded":
                error = (job.get("error") or {}).get("message", "")
                print(json.dumps(summary | {"state": job["state"], "error": error}))
                return fail(f"job {job['id']} {job['state']}: {error}", EXIT_FAILURE)
            artifacts = []
            for art in client.artifacts(job["id"]):
                entry = {"name": art["name"], "size": art["size"], "url": f"{base}{art['href']}"}
                if args.output:
                    Path(args.output).mkdir(parents=True, exist_ok=True)
                    target = client.download(
                        job["id"], art["name"], Path(args.output) / art["name"]
                    )
                    entry["path"] = str(target.resolve())
                artifacts.append(entry)
        except ApiError as exc:
            return fail(str(exc), EXIT_BAD_INPUT if 400 <= exc.status < 500 else EXIT_FAILURE)
        except httpx.TransportError as exc:
            return fail(f"cannot reach {base}: {type(exc).__name__}: {exc}", EXIT_FAILURE)
        except KeyboardInterrupt:
            running = f"; job {job['id']} goes on on the server" if job else ""
            return fail(f"interrupted{running}", EXIT_FAILURE)
    print(json.dumps(summary | {"state": "succeeded", "artifacts": artifacts}))
    return EXIT_OK


def _wait_with_bar(client: Any, job_id: str) -> dict[str, Any]:
    from tqdm import tqdm

    # no bar when stderr is not a terminal (a log file, a pipe), as for reconstruct
    with tqdm(
        total=100,
        unit="%",
        desc=job_id,
        file=sys.stderr,
        leave=True,
        disable=not sys.stderr.isatty(),
    ) as bar:

        def update(job: dict[str, Any]) -> None:
            progress = job.get("progress") or {}
            done = int(round(100 * float(progress.get("fraction") or 0.0)))
            bar.set_postfix_str(f"{job['state']} {progress.get('stage', '')}")
            bar.update(max(0, done - bar.n))

        return client.wait(job_id, on_progress=update)


SUBMIT_EXAMPLES = """examples:
  tomoseg submit demo.h5 --algorithm fbp --wait -o results/
  tomoseg submit scan.h5 --algorithm sirt --param iterations=50 --resumable --wait
  tomoseg submit --dataset ds_0123 --algorithm tv --param lambda=0.05 --server http://host:8000
prints one JSON line on stdout (job, dataset, state, artifacts); exit 0 done, 2 bad input, 1 failure
"""


def register(subparsers: Any) -> None:
    serve = subparsers.add_parser(
        "serve", help="run the API with the embedded executor (or --broker for Celery)"
    )
    serve.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="port (default 8000)")
    serve.add_argument(
        "--data-dir",
        dest="data_dir",
        type=Path,
        default=None,
        help="state and files (default ./data or $TOMOSEG_DATA_DIR)",
    )
    serve.add_argument(
        "--broker", dest="broker_url", default=None, help="redis://... to use Celery workers"
    )
    serve.add_argument(
        "--database",
        dest="database_url",
        default=None,
        help="SQLAlchemy URL (default SQLite in the data dir)",
    )
    serve.add_argument(
        "--workers", dest="local_workers", type=int, default=None, help="local worker processes"
    )
    serve.add_argument(
        "--log-level",
        default="info",
        choices=["critical", "error", "warning", "info", "debug"],
        help="uvicorn log level; debug also logs every request (default info)",
    )
    serve.set_defaults(func=cmd_serve)

    worker = subparsers.add_parser("worker", help="run a Celery worker (queues cpu, gpu)")
    worker.add_argument(
        "--broker",
        dest="broker_url",
        default=None,
        help="redis://... (default $TOMOSEG_BROKER_URL)",
    )
    worker.add_argument(
        "--data-dir",
        dest="data_dir",
        type=Path,
        default=None,
        help="the API's data dir, the same path on every machine (default $TOMOSEG_DATA_DIR)",
    )
    worker.add_argument(
        "--database",
        dest="database_url",
        default=None,
        help="the API's job store URL (default $TOMOSEG_DATABASE_URL)",
    )
    worker.add_argument(
        "--queues", default="cpu,gpu", help="comma-separated queues to consume (default cpu,gpu)"
    )
    worker.add_argument("--concurrency", type=int, default=1, help="jobs run at once (default 1)")
    worker.add_argument(
        "--pool",
        default="prefork",
        choices=["prefork", "solo", "threads"],
        help="Celery pool (default prefork)",
    )
    worker.add_argument("--name", default=None, help="node name, e.g. cpu1@%%h")
    worker.add_argument(
        "--log-level",
        default="info",
        choices=["critical", "error", "warning", "info", "debug"],
        help="Celery log level (default info)",
    )
    worker.set_defaults(func=cmd_worker)

    submit = subparsers.add_parser(
        "submit",
        help="upload FILE, run an algorithm on the service, fetch the results",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=SUBMIT_EXAMPLES,
    )
    submit.add_argument("file", nargs="?", help="dataset file (.h5 / .npy)")
    submit.add_argument(
        "-a", "--algorithm", required=True, help="fbp, sirt, ..., dalm, shape3d, siren, spectral"
    )
    submit.add_argument(
        "--server",
        default=os.environ.get("TOMOSEG_SERVER", "http://127.0.0.1:8000"),
        help="API base URL (default $TOMOSEG_SERVER or http://127.0.0.1:8000)",
    )
    submit.add_argument(
        "-p",
        "--param",
        action="append",
        metavar="KEY=VALUE",
        help="algorithm parameter, repeatable; VALUE is JSON where it parses, else a string",
    )
    submit.add_argument("--geometry", help="geometry JSON file")
    submit.add_argument("--dataset", help="use an uploaded dataset id instead of FILE")
    submit.add_argument("--resumable", action="store_true", help="upload with tus (resumable)")
    submit.add_argument("--wait", action="store_true", help="wait with a progress bar")
    submit.add_argument(
        "-o", "--output", help="download the artifacts into this folder (with --wait)"
    )
    submit.add_argument("--api-key", default=None, help="or $TOMOSEG_API_KEY")
    submit.set_defaults(func=cmd_submit)
