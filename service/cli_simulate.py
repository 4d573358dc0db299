"""``tomoseg simulate``: synthetic datasets (Data Exchange + ground truth) from analytic phantoms."""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2

EPILOG = """\
examples:
  tomoseg simulate shepp_logan -o sl.h5
  tomoseg simulate foam -o foam.h5 --size 256 --angles 30 --noise 0.02 --seed 7
  tomoseg simulate six_materials -o six.h5 --angles 60 --arc 120       # limited angle
  tomoseg simulate shepp_logan_3d -o sl3d.h5 --type cone3d --size 64 --photons 1e4
  tomoseg simulate shepp_logan -o off.h5 --center-offset 2.5          # a shifted rotation axis
  tomoseg simulate ring -o ring.h5 --geometry my_geometry.json
  tomoseg simulate --list

The data file is APS Data Exchange (/exchange/data (angles, rows, cols), rows = 1 in 2D,
/exchange/theta in degrees, /tomoseg/geometry); --photons writes raw counts with
/exchange/data_white and /exchange/data_dark instead of line integrals. The truth goes to
FILE.truth.h5 (/volume, /labels, /attenuations, /materials, /clean noise-free data).
"""


def _fail(message: str, code: int = EXIT_BAD_INPUT) -> int:
    print(f"tomoseg simulate: {message}", file=sys.stderr)
    return code


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="write a synthetic dataset and its ground truth",
        description=(
            "Simulate projections of an analytic phantom with exact line integrals (no inverse "
            "crime), optional relative Gaussian noise or Poisson photon noise, seeded."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("phantom", nargs="?", metavar="PHANTOM", help="phantom name (see --list)")
    p.add_argument(
        "-o", "--output", type=Path, metavar="FILE.h5", help="Data Exchange file to write"
    )
    p.add_argument(
        "--geometry",
        type=Path,
        metavar="G.json",
        help="geometry JSON (contract v1); replaces --type/--angles/--arc/--size",
    )
    p.add_argument(
        "--type",
        dest="geometry_type",
        choices=("parallel2d", "fan2d", "parallel3d", "cone3d"),
        default=None,
        help="acquisition geometry (default parallel2d, or parallel3d for 3D phantoms)",
    )
    p.add_argument(
        "--angles", type=int, default=None, metavar="N", help="number of angles (default 180)"
    )
    p.add_argument(
        "--arc",
        type=float,
        default=None,
        metavar="DEG",
        help="angular range in degrees, endpoint excluded (default 180 parallel, 360 fan/cone)",
    )
    p.add_argument(
        "--size", type=int, default=None, metavar="N", help="grid size N (N x N [x N], default 128)"
    )
    p.add_argument(
        "--noise",
        type=float,
        default=0.0,
        metavar="ETA",
        help="relative Gaussian noise ||e|| / ||p|| (e.g. 0.02; default 0)",
    )
    p.add_argument(
        "--photons",
        type=float,
        default=None,
        metavar="N0",
        help="incident photons per ray: Poisson noise, raw counts with flat/dark fields",
    )
    p.add_argument(
        "--center-offset",
        type=float,
        default=0.0,
        metavar="PX",
        help="rotation axis offset in detector pixels used to make the data (default 0)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="S",
        help="seed of noise and random phantoms (default 0)",
    )
    p.add_argument("--list", action="store_true", help="list the phantoms and exit")
    p.set_defaults(func=main)


def _is_3d(phantom: str) -> bool:
    """Whether the named phantom exists only in 3D (``*_3d`` and the shape3d mesh phantoms)."""
    if phantom.endswith("_3d"):
        return True
    from algorithms.shape3d.phantoms import PHANTOMS as MESH_PHANTOMS

    return phantom in MESH_PHANTOMS


def _geometry(args: argparse.Namespace, is3d: bool) -> Any:
    from algorithms.geometry_schema import parse_geometry
    from algorithms.simulate import default_geometry

    if args.geometry is not None:
        clash = [
            f"--{name}"
            for name, value in (
                ("type", args.geometry_type),
                ("angles", args.angles),
                ("arc", args.arc),
                ("size", args.size),
            )
            if value is not None
        ]
        if clash:
            raise ValueError(f"--geometry already fixes the geometry; drop {', '.join(clash)}")
        try:
            text = args.geometry.read_text(encoding="utf-8")
        except OSError as exc:
            raise ValueError(f"cannot read {args.geometry}: {exc.strerror}") from None
        spec = parse_geometry(text)
        if spec.needs_center_estimate:
            raise ValueError('a simulation needs a numeric center_offset, not "auto"')
        geo = spec.to_geometry()
        if args.center_offset:
            geo = geo.with_center_offset(args.center_offset)
        return geo
    kind = args.geometry_type or ("parallel3d" if is3d else "parallel2d")
    size = 128 if args.size is None else args.size
    if args.arc is not None and not 0 < abs(args.arc) <= 360:
        # 0 gives one repeated angle; beyond a full turn angles repeat: neither is a scan
        raise ValueError(f"--arc must lie in (0, 360] degrees (or [-360, 0)), got {args.arc:g}")
    geo = default_geometry(kind, size=size, angles=args.angles, arc_deg=args.arc)
    if not args.center_offset:
        return geo
    return _widened(geo, args.center_offset).with_center_offset(args.center_offset)


def _widened(geo: Any, center_offset: float) -> Any:
    """The default detector covers the grid; a shifted axis moves the object sideways by up to
    ``center_offset`` pixels, so widen the detector by that much on each side (no truncation)."""
    from dataclasses import replace

    extra = 2 * math.ceil(abs(center_offset))
    if hasattr(geo, "det_cols"):
        return replace(geo, det_cols=int(geo.det_cols) + extra)
    return replace(geo, det_count=int(geo.det_count) + extra)


def main(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from algorithms.io.exchange import truth_path, write_simulated
    from algorithms.simulate import SimulationRequest, available_phantoms, simulate

    if args.list:
        print("\n".join(sorted(available_phantoms())))
        return EXIT_OK
    if not args.phantom:
        return _fail("a PHANTOM name is needed (tomoseg simulate --list shows them)")
    if args.output is None:
        return _fail("-o FILE.h5 is needed")
    if args.output.is_dir():
        return _fail(f"-o {args.output} is a directory; give a file name such as scan.h5")
    try:  # a folder that cannot be made or written is a usage error, found before the run
        args.output.absolute().parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=args.output.absolute().parent):
            pass
    except OSError as exc:
        return _fail(f"-o {args.output}: its folder cannot be written ({exc.strerror or exc})")
    is3d = _is_3d(args.phantom)
    try:
        geometry = _geometry(args, is3d)
        request = SimulationRequest(
            geometry=geometry, noise=args.noise, photons=args.photons, seed=args.seed
        )
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first.get("loc", ()))
        return _fail(f"invalid geometry: {where}: {first.get('msg')}")
    except ValueError as exc:
        return _fail(str(exc))
    try:
        sim = simulate(args.phantom, request)
        data_path, truth = write_simulated(args.output, sim)
    except ValueError as exc:
        return _fail(str(exc))
    except OSError as exc:
        return _fail(f"cannot write {args.output}: {exc.strerror or exc}", EXIT_FAILURE)
    summary = {
        "data": str(data_path),
        "truth": str(truth_path(data_path)) if truth else None,
        "phantom": args.phantom,
        "geometry": geometry.type,
        "shape": list(sim.data.shape) if sim.data is not None else None,
        "noise": args.noise,
        "photons": args.photons,
        "seed": args.seed,
        "warnings": list(sim.meta.get("warnings", [])),
    }
    for note in summary["warnings"]:
        print(f"tomoseg simulate: warning: {note}", file=sys.stderr)
    print(json.dumps(summary))
    return EXIT_OK
