"""``tomoseg reconstruct``: run one catalogue algorithm locally on a dataset file, no service."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2

EPILOG = """\
examples:
  tomoseg reconstruct sl.h5 --algorithm fbp --param filter=hann -o out/
  tomoseg reconstruct sl.h5 --algorithm sirt --param iterations=200 --param relaxation=1.5 -o out/
  tomoseg reconstruct sl.h5 --algorithm tv --param lambda=0.05 --device cuda -o out/
  tomoseg reconstruct scan.nxs --algorithm cgls --geometry geometry.json -o out/
  tomoseg reconstruct scan.h5 --algorithm fbp --rows 100:164 -o slab/       # a slab of rows
  tomoseg reconstruct --list

Parameters are those of GET /v1/algorithms (tomoseg reconstruct --list --algorithm NAME shows
them); a value is parsed as JSON where it parses (numbers, true/false, lists, objects), otherwise
taken as a string. Outputs (volume.h5, convergence.json, ...) are written atomically to OUTDIR and
a one-line JSON summary is printed. Exit codes: 0 done, 2 bad input, 1 failure.
"""


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "reconstruct",
        help="reconstruct a dataset file locally",
        description=(
            "Run one algorithm of the catalogue on a Data Exchange, NXtomo or .npy(+json) file and "
            "write its outputs, exactly as a service job would."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", nargs="?", type=Path, metavar="FILE", help="dataset file")
    p.add_argument("-a", "--algorithm", metavar="NAME", help="algorithm name, e.g. fbp, sirt, tv")
    p.add_argument(
        "--geometry",
        type=Path,
        metavar="G.json",
        help="geometry JSON overriding the file's /tomoseg/geometry",
    )
    p.add_argument(
        "-p",
        "--param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="algorithm parameter (repeatable), e.g. --param iterations=50",
    )
    p.add_argument(
        "--device",
        choices=("cpu", "cuda"),
        default=None,
        help="compute device (default: the algorithm's default, cpu)",
    )
    p.add_argument("-o", "--outdir", type=Path, metavar="OUTDIR", help="folder for the outputs")
    p.add_argument(
        "--rows",
        metavar="START:STOP",
        default=None,
        help="reconstruct only detector rows [START, STOP) of a parallel3d dataset",
    )
    p.add_argument(
        "--reference",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="extra file a parameter refers to (e.g. a calibration), as NAME=PATH",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar even on a terminal")
    p.add_argument(
        "--list", action="store_true", help="list algorithms (with --algorithm: its parameters)"
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks of failures")
    p.set_defaults(func=main)


def _fail(message: str, code: int = EXIT_BAD_INPUT) -> int:
    print(f"tomoseg reconstruct: {message}", file=sys.stderr)
    return code


def parse_value(text: str) -> Any:
    """JSON where it parses (numbers, booleans, lists, objects, null), else the string itself."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_params(items: list[str], option: str = "--param") -> dict[str, Any]:
    """``["key=value", ...]`` -> dict; ValueError naming a malformed item and its ``option``."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{option} {item!r} is not KEY=VALUE")
        out[key.strip()] = parse_value(value)
    return out


def _parse_rows(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    start, sep, stop = text.partition(":")
    try:
        rows = (int(start), int(stop))
    except ValueError:
        raise ValueError(f"--rows {text!r} is not START:STOP") from None
    if not sep or rows[0] < 0 or rows[1] <= rows[0]:
        raise ValueError(f"--rows {text!r} needs 0 <= START < STOP")
    return rows


def _validation_message(exc: Any) -> str:
    parts = []
    for err in exc.errors()[:3]:
        where = ".".join(str(x) for x in err.get("loc", ())) or "params"
        parts.append(f"{where}: {err.get('msg')}")
    return "; ".join(parts)


class _Progress:
    """Progress function of the job context: a tqdm bar on a terminal, nothing when piped."""

    def __init__(self, enabled: bool) -> None:
        self.bar: Any = None
        self.enabled = enabled
        self.started = time.monotonic()
        if enabled:
            import shutil

            from tqdm import tqdm

            # a terminal reporting no size (e.g. under `script`) makes tqdm hide the bar entirely
            size = shutil.get_terminal_size((100, 24))
            self.bar = tqdm(
                total=1000,
                unit="",
                file=sys.stderr,
                ncols=size.columns or 100,
                nrows=size.lines or 24,
                bar_format="{desc} {percentage:3.0f}%|{bar}| {elapsed}",
            )

    def __call__(
        self,
        *,
        stage: str,
        fraction: float,
        iteration: int | None = None,
        iterations: int | None = None,
        message: str = "",
    ) -> None:
        if self.bar is None:
            return
        parts = [stage[:40]]
        if iteration is not None:
            parts.append(f"it {iteration}/{iterations}")
        if message:
            parts.append(message[:40])
        elapsed = time.monotonic() - self.started
        # time left from the job fraction (tqdm's rate estimate jumps with uneven updates)
        if 0.01 < fraction < 1.0:
            parts.append(f"({elapsed * (1.0 - fraction) / fraction:.0f} s left)")
        self.bar.set_description_str(" ".join(parts), refresh=False)
        self.bar.update(max(0, int(round(1000 * fraction)) - self.bar.n))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _list(algorithm: str | None) -> int:
    from workers.catalog import catalog, get_entry

    if algorithm:
        try:
            entry = get_entry(algorithm)
        except KeyError as exc:
            return _fail(str(exc.args[0]))
        schema = entry.params.model_json_schema(by_alias=True)
        print(
            json.dumps({"name": entry.name, "version": entry.version, "params": schema}, indent=2)
        )
        return EXIT_OK
    for name, entry in catalog().items():
        print(f"{name:20s} {entry.version:8s} {entry.summary}")
    return EXIT_OK


def main(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from workers.catalog import get_entry, load_pipeline

    if args.list:
        return _list(args.algorithm)
    if args.file is None:
        return _fail("a dataset FILE is needed")
    if not args.algorithm:
        return _fail("--algorithm NAME is needed (tomoseg reconstruct --list shows them)")
    if args.outdir is None:
        return _fail("-o OUTDIR is needed")
    blocking = next(
        (d for d in (args.outdir, *args.outdir.parents) if d.exists() and not d.is_dir()), None
    )
    if blocking is not None:
        return _fail(f"-o {args.outdir}: {blocking} exists and is not a folder")
    try:
        entry = get_entry(args.algorithm)
    except KeyError as exc:
        return _fail(str(exc.args[0]))
    try:
        raw_params = parse_params(args.param)
        if args.device is not None:
            raw_params["device"] = args.device
        params = entry.params.model_validate(raw_params)
    except ValidationError as exc:
        return _fail(f"bad parameter for {entry.name}: {_validation_message(exc)}")
    except ValueError as exc:
        return _fail(str(exc))
    if getattr(params, "device", "cpu") == "cuda" and entry.uses_device:  # dalm ignores it
        from algorithms.operators.base import resolve_device

        try:
            resolve_device("cuda")
        except ValueError as exc:
            return _fail(str(exc))
    geometry: dict[str, Any] | None = None
    if args.geometry is not None:
        try:
            geometry = json.loads(args.geometry.read_text(encoding="utf-8"))
        except OSError as exc:
            return _fail(f"cannot read {args.geometry}: {exc.strerror}")
        except json.JSONDecodeError as exc:
            return _fail(f"{args.geometry} is not valid JSON: {exc.msg} (line {exc.lineno})")
        if not isinstance(geometry, dict):
            return _fail(f"{args.geometry} must hold a geometry JSON object, not {geometry!r:.40}")
    try:
        rows = _parse_rows(args.rows)
        references = dict(parse_params(args.reference, option="--reference"))
    except ValueError as exc:
        return _fail(str(exc))
    if rows is not None and not entry.takes_rows:
        return _fail(f"{entry.name} reconstructs the whole dataset; it does not take --rows")
    if not args.file.exists():
        return _fail(f"{args.file} does not exist")
    from algorithms.io.datasets import DatasetError, inspect_dataset

    try:
        info = inspect_dataset(args.file, geometry=geometry)
    except DatasetError as exc:
        return _fail(str(exc))
    except (ValueError, TypeError, OverflowError, RecursionError, MemoryError) as exc:
        return _fail(f"{args.file.name} is not usable: {type(exc).__name__}: {exc}")
    mismatch = entry.mismatch(info["kind"], info["geometry"]["type"])
    if mismatch is not None:
        return _fail(f"{mismatch[1]} ({args.file.name})")
    try:  # made now, so an output folder that cannot exist is a usage error before the run
        args.outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _fail(f"-o {args.outdir}: cannot create the folder ({exc.strerror or exc})")
    from workers.pipelines.context import JobCancelled, JobContext

    def resolve(ref: str) -> Path:
        return Path(str(references.get(ref, ref)))

    progress = _Progress(enabled=sys.stderr.isatty() and not args.quiet)
    ctx = JobContext(
        dataset_path=args.file,
        outdir=args.outdir,
        geometry=geometry,
        progress=progress,
        resolve_reference=resolve,
        rows=rows,
    )
    try:
        pipeline = load_pipeline(entry)
        summary = pipeline(ctx, params)
    except DatasetError as exc:
        progress.close()
        return _fail(str(exc))
    except (JobCancelled, KeyboardInterrupt):
        progress.close()
        return _fail("interrupted", EXIT_FAILURE)
    except Exception as exc:  # noqa: BLE001 - one line for users; --debug shows the traceback
        progress.close()
        if args.debug or os.environ.get("TOMOSEG_DEBUG"):
            raise
        return _fail(f"{entry.name} failed: {type(exc).__name__}: {exc}", EXIT_FAILURE)
    progress.close()
    for note in (summary or {}).get("warnings") or []:  # a result to be wary of: say so
        print(f"tomoseg reconstruct: warning: {note}", file=sys.stderr)
    from algorithms.io.outputs import to_json_safe

    print(json.dumps(to_json_safe({"outdir": str(args.outdir), **(summary or {})}), default=str))
    return EXIT_OK
