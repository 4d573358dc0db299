"""Projector speed and accuracy beside ASTRA's CPU projectors, measured in the same run.

Run from the repository root: ``python -m benchmarks.bench_projectors [--quick]``. Prints a table
and writes ``benchmarks/results/projectors.json``. Times are medians over repeats; ratios are to
ASTRA measured in the same process (the machine is shared and noisy). Accuracy is the relative RMS
error against exact analytic line integrals of the Shepp-Logan ellipses (rasterised with 4x4
supersampling on the same grid), over all rays. "build" is the projector's set-up plus its first
forward call (matrix assembly for 2D / parallel3d, sampling grids for cone3d).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from algorithms.geometry import Cone3D, Fan2D, Geometry, Parallel2D, Parallel3D, VolumeGrid
from algorithms.operators._sparse import clear_matrix_cache
from algorithms.operators.projector import Method, make_projector
from algorithms.phantoms.analytic import line_integrals, rasterize
from algorithms.phantoms.shepp_logan import shepp_logan_3d_phantom, shepp_logan_phantom
from algorithms.rays import ray_bundle
from benchmarks.paths import results_path

RESULTS = Path(__file__).resolve().parent / "results" / "projectors.json"


def median_time(fn: Callable[[], Any], repeats: int) -> float:
    fn()  # warm-up (first-call allocations, lazy tensors)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def interleaved_medians(fns: dict[str, Callable[[], Any]], repeats: int) -> dict[str, float]:
    """Median time of each function, measured round-robin so that load changes on the shared
    machine hit every contender alike."""
    for fn in fns.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(ts) for name, ts in times.items()}


def _angles(count: int, stop_deg: float) -> tuple[float, ...]:
    return tuple(math.radians(stop_deg * k / count) for k in range(count))


def _rel_rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _phantom(geometry: Geometry):
    n = geometry.volume.shape[-1] * geometry.volume.voxel_size[-1]
    base = shepp_logan_phantom() if geometry.ndim == 2 else shepp_logan_3d_phantom()
    return base.scaled(0.95 * n / 2).shapes


def bench_case(
    name: str,
    geometry: Geometry,
    astra_kind: str | None,
    repeats: int,
    accuracy: bool,
    method: Method = "auto",
) -> dict[str, Any]:
    """Build time, forward and adjoint medians of ours (and ASTRA's when it applies)."""
    supersample = 4 if geometry.ndim == 2 else 2
    x = torch.from_numpy(rasterize(_phantom(geometry), geometry.volume, supersample=supersample))
    clear_matrix_cache()
    start = time.perf_counter()
    op = make_projector(geometry, method=method)
    y = op.forward(x)  # the build includes the first call (lazy tensors, sampling grids)
    build = time.perf_counter() - start
    row: dict[str, Any] = {
        "case": name,
        "method": method,
        "volume": list(geometry.volume.shape),
        "data": list(geometry.data_shape),
        "build_s": build,
    }
    contenders: dict[str, Callable[[], Any]] = {
        "forward_s": lambda: op.forward(x),
        "adjoint_s": lambda: op.adjoint(y),
    }
    exact = None
    if accuracy:
        origins, directions = ray_bundle(geometry)
        exact = line_integrals(_phantom(geometry), origins, directions)
        row["rel_rms_vs_exact"] = _rel_rms(y.numpy(), exact)
    from algorithms import _astra

    if astra_kind is not None and _astra.astra_available():
        assert isinstance(geometry, Parallel2D | Fan2D)
        with _astra.Session2D(geometry, astra_kind) as session:
            image = x.numpy()
            sino = session.fp(image)
            row["astra_kind"] = astra_kind
            row["rel_rms_vs_astra"] = _rel_rms(y.numpy(), sino)
            if exact is not None:
                row["astra_rel_rms_vs_exact"] = _rel_rms(sino, exact)
            contenders["astra_forward_s"] = lambda: session.fp(image)
            contenders["astra_adjoint_s"] = lambda: session.bp(sino)
            row.update(interleaved_medians(contenders, repeats))
        row["forward_ratio"] = row["forward_s"] / row["astra_forward_s"]
        row["adjoint_ratio"] = row["adjoint_s"] / row["astra_adjoint_s"]
    else:
        row.update(interleaved_medians(contenders, repeats))
    return row


def bench_slice_baseline(geometry: Parallel3D, repeats: int) -> dict[str, Any]:
    """ASTRA has no 3D CPU code: its 2D CPU projector slice by slice is the baseline we can run."""
    from algorithms import _astra

    if not _astra.astra_available():
        return {}
    slice_geometry = geometry.slice_geometry()
    nz = geometry.volume.shape[0]
    image = np.random.default_rng(0).random(slice_geometry.volume.shape, dtype=np.float32)
    with _astra.Session2D(slice_geometry, "linear") as session:
        sino = session.fp(image)
        fp = median_time(lambda: session.fp(image), repeats)
        bp = median_time(lambda: session.bp(sino), repeats)
    return {"astra_forward_s": fp * nz, "astra_adjoint_s": bp * nz, "astra_kind": "linear 2D x nz"}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller problems, fewer repeats")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    args.out = results_path(args.out, RESULTS, args.quick)
    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    n2, n3, repeats = (128, 48, 3) if args.quick else (256, 128, 11)
    grid2 = VolumeGrid(shape=(n2, n2), voxel_size=(1.0, 1.0))
    grid3 = VolumeGrid(shape=(n3, n3, n3), voxel_size=(1.0, 1.0, 1.0))
    parallel = Parallel2D(angles=_angles(180, 180), det_count=n2, volume=grid2)
    fan = Fan2D(
        angles=_angles(360, 360),
        det_count=int(1.5 * n2),
        source_origin=2.0 * n2,
        origin_detector=1.0 * n2,
        volume=grid2,
    )
    par3 = Parallel3D(angles=_angles(180, 180), det_rows=n3, det_cols=n3, volume=grid3)
    cone = Cone3D(
        angles=_angles(180, 360),
        det_rows=n3,
        det_cols=n3,
        det_spacing=(1.5, 1.5),
        source_origin=3.0 * n3,
        origin_detector=1.5 * n3,
        volume=grid3,
    )
    rows = [
        bench_case("parallel2d linear", parallel, "linear", repeats, True),
        bench_case("parallel2d vs strip", parallel, "strip", repeats, True),
        bench_case("fan2d", fan, "line_fanflat", repeats, True),
        bench_case("parallel2d free", parallel, "linear", repeats, True, method="matrix-free"),
    ]
    r3 = bench_case("parallel3d", par3, None, max(1, repeats // 3), False)
    r3.update(bench_slice_baseline(par3, repeats))
    rows.append(r3)
    rows.append(bench_case("cone3d", cone, None, 1, False))
    for r in rows:
        for key in ("forward", "adjoint"):
            if f"astra_{key}_s" in r and f"{key}_ratio" not in r:
                r[f"{key}_ratio"] = r[f"{key}_s"] / r[f"astra_{key}_s"]
    _print_table(rows)
    result = {
        "benchmark": "projectors",
        "quick": args.quick,
        "threads": torch.get_num_threads(),
        "machine": platform.machine(),
        "torch": torch.__version__,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    return result


def _fmt(value: Any, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _print_table(rows: list[dict[str, Any]]) -> None:
    header = (
        f"{'case':<20} {'data':>14} {'build s':>8} {'fwd s':>8} {'adj s':>8} {'ASTRA':>13} "
        f"{'A fwd s':>8} {'A adj s':>8} {'fwd x':>6} {'adj x':>6} {'err':>7} {'A err':>7} "
        f"{'vs A':>7}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['case']:<20} {'x'.join(map(str, r['data'])):>14} {r['build_s']:8.3f} "
            f"{r['forward_s']:8.4f} {r['adjoint_s']:8.4f} {r.get('astra_kind', '-'):>13} "
            f"{_fmt(r.get('astra_forward_s'), '8.4f'):>8} {_fmt(r.get('astra_adjoint_s'), '8.4f'):>8} "
            f"{_fmt(r.get('forward_ratio'), '6.2f'):>6} {_fmt(r.get('adjoint_ratio'), '6.2f'):>6} "
            f"{_fmt(r.get('rel_rms_vs_exact'), '7.4f'):>7} "
            f"{_fmt(r.get('astra_rel_rms_vs_exact'), '7.4f'):>7} "
            f"{_fmt(r.get('rel_rms_vs_astra'), '7.4f'):>7}"
        )


if __name__ == "__main__":
    main()
