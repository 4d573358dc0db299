"""Data path: simulation cost and noise accuracy, dataset I/O (full vs slab), classic pipelines end to end.

Run from the repository root: ``python -m benchmarks.bench_data [--quick]``. Prints tables and
writes ``benchmarks/results/data.json``. Times are medians; ratios are to a baseline measured in
the same run (the machine is shared and noisy):

1. simulation: exact analytic line integrals vs one forward projection of the rasterised truth
   with our projector (the baseline), Shepp-Logan and the 150-hole foam;
2. noise: measured eta against the requested one; Poisson round trip (raw counts, flat/dark, -log)
   error against the expected 1 / sqrt(N0 exp(-p));
3. I/O: Data Exchange 3D write, full load, 16-row slab load (ratio to full), inspect;
4. pipelines: ``workers.pipelines.classic.run`` (what ``tomoseg reconstruct`` calls) on
   Shepp-Logan with 30 angles, eta = 0.02 (and 180 angles noise-free), beside ASTRA CPU FBP/SIRT
   on the same data where astra-toolbox is installed.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from algorithms.geometry_schema import geometry_to_json
from algorithms.io.datasets import inspect_dataset, load_dataset
from algorithms.io.exchange import write_data_exchange, write_simulated
from algorithms.io.outputs import read_volume
from algorithms.metrics import psnr, ssim
from algorithms.simulate import SimulationRequest, default_geometry, simulate
from benchmarks.paths import results_path

RESULTS = Path(__file__).resolve().parent / "results" / "data.json"


def median_time(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def bench_simulation(size: int, repeats: int) -> list[dict[str, Any]]:
    from algorithms.operators.projector import make_projector

    geo = default_geometry("parallel2d", size=size, angles=180)
    rows = []
    for name in ("shepp_logan", "foam"):
        t_sim, sim = median_time(
            lambda n=name: simulate(n, SimulationRequest(geometry=geo)), repeats
        )
        op = make_projector(geo)
        x = torch.as_tensor(sim.volume)
        op.forward(x)  # warm-up (matrix build)
        t_fp, proj = median_time(lambda op=op, x=x: op.forward(x), repeats)
        diff = np.linalg.norm(proj.numpy() - sim.clean) / np.linalg.norm(sim.clean)
        rows.append(
            {
                "phantom": name,
                "shape": list(geo.data_shape),
                "analytic_s": t_sim,
                "projector_fp_s": t_fp,
                "ratio_to_fp": t_sim / t_fp,
                "projector_vs_analytic_rel_rms": float(diff),
            }
        )
    return rows


def bench_noise(size: int) -> list[dict[str, Any]]:
    geo = default_geometry("parallel2d", size=size, angles=90)
    rows: list[dict[str, Any]] = []
    for eta in (0.01, 0.03):
        sim = simulate("shepp_logan", SimulationRequest(geometry=geo, noise=eta, seed=1))
        measured = np.linalg.norm(sim.data - sim.clean) / np.linalg.norm(sim.clean)
        rows.append({"kind": "gaussian", "requested": eta, "measured": float(measured)})
    with tempfile.TemporaryDirectory() as tmp:
        for photons in (1e3, 1e4):
            sim = simulate("shepp_logan", SimulationRequest(geometry=geo, photons=photons, seed=1))
            path, _ = write_simulated(Path(tmp) / "p.h5", sim)
            ds = load_dataset(path)
            err = ds.data - sim.clean
            # Poisson: var(-log I) ~ 1 / (N0 exp(-p)) for large counts
            expected = np.sqrt(np.mean(np.exp(sim.clean) / photons))
            rows.append(
                {
                    "kind": "poisson",
                    "requested": photons,
                    "measured": float(np.sqrt(np.mean(err**2))),
                    "expected_rms": float(expected),
                }
            )
    return rows


def bench_io(size: int, angles: int, repeats: int) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    geo = default_geometry("parallel3d", size=size, angles=angles)
    data = rng.random(geo.data_shape, dtype=np.float32)
    theta = np.rad2deg(geo.angles_array())
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "v.h5"
        t_write, _ = median_time(
            lambda: write_data_exchange(path, data, theta, geometry_to_json(geo)), repeats
        )
        t_full, _ = median_time(lambda: load_dataset(path), repeats)
        t_slab, _ = median_time(lambda: load_dataset(path, rows=(0, 16)), repeats)
        t_inspect, _ = median_time(lambda: inspect_dataset(path), repeats)
    return {
        "shape": list(geo.data_shape),
        "megabytes": data.nbytes / 1e6,
        "write_s": t_write,
        "load_full_s": t_full,
        "load_slab16_s": t_slab,
        "slab_ratio_to_full": t_slab / t_full,
        "inspect_s": t_inspect,
        "inspect_ratio_to_full": t_inspect / t_full,
    }


def _astra_rows(sim: Any, truth: np.ndarray) -> list[dict[str, Any]]:
    try:
        from algorithms._astra import astra_available, reconstruct_2d
    except ImportError:
        return []
    if not astra_available():
        return []
    rows = []
    for label, algo, its, opts in (
        ("astra FBP (hann)", "FBP", 1, {"FilterType": "hann"}),
        ("astra SIRT x100", "SIRT", 100, {"MinConstraint": 0.0}),
        ("astra CGLS x20", "CGLS", 20, {}),
    ):
        start = time.perf_counter()
        rec = reconstruct_2d(sim.geometry, sim.data, algo, iterations=its, options=opts)
        seconds = time.perf_counter() - start
        rows.append(
            {
                "algorithm": label,
                "psnr": psnr(rec, truth),
                "ssim": ssim(rec, truth),
                "seconds": seconds,
            }
        )
    return rows


def bench_pipelines(
    size: int, cases: list[tuple[int, float]], with_tv_everywhere: bool = False
) -> list[dict[str, Any]]:
    from workers.params.classic import CGLSParams, FBPParams, SARTParams, SIRTParams, TVParams
    from workers.pipelines.classic import run
    from workers.pipelines.context import JobContext

    algorithms = [
        ("fbp (hann)", FBPParams(filter="hann")),
        ("sirt x100", SIRTParams(iterations=100)),
        ("sart 1 sweep", SARTParams(iterations=1)),
        ("cgls x20", CGLSParams(iterations=20)),
        ("tv (auto lambda) x300", TVParams()),
    ]
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        # warm-up: numba compilation, matrix builds and imports are not part of the timings
        warm_geo = default_geometry("parallel2d", size=32, angles=8)
        warm, _ = write_simulated(
            Path(tmp) / "warm.h5", simulate("ring", SimulationRequest(geometry=warm_geo))
        )
        for _, params in algorithms:
            small = (
                params.model_copy(update={"iterations": 2})
                if hasattr(params, "iterations")
                else params
            )
            run(JobContext(dataset_path=warm, outdir=Path(tmp) / "warm"), small)
        for angles, eta in cases:
            geo = default_geometry("parallel2d", size=size, angles=angles)
            sim = simulate("shepp_logan", SimulationRequest(geometry=geo, noise=eta, seed=3))
            path, _ = write_simulated(Path(tmp) / "sl.h5", sim)
            rows = []
            fbp_time = None
            for label, params in algorithms:
                if label.startswith("tv") and angles > 60 and not with_tv_everywhere:
                    continue  # TV's target case is the sparse-view one; 180 angles only costs time
                start = time.perf_counter()
                run(JobContext(dataset_path=path, outdir=Path(tmp) / "out"), params)
                seconds = time.perf_counter() - start
                vol, _ = read_volume(Path(tmp) / "out" / "volume.h5")
                fbp_time = fbp_time or seconds
                rows.append(
                    {
                        "algorithm": label,
                        "psnr": psnr(vol, sim.volume),
                        "ssim": ssim(vol, sim.volume),
                        "seconds": seconds,
                        "ratio_to_fbp": seconds / fbp_time,
                    }
                )
            astra = _astra_rows(sim, sim.volume)
            twins = {
                "fbp (hann)": "astra FBP (hann)",
                "sirt x100": "astra SIRT x100",
                "cgls x20": "astra CGLS x20",
            }
            by_label = {r["algorithm"]: r for r in astra}
            for r in rows:  # our pipeline (load + reconstruct + write) against ASTRA's bare call
                twin = by_label.get(twins.get(r["algorithm"], ""))
                if twin is not None:
                    r["ratio_to_astra"] = r["seconds"] / twin["seconds"]
                    r["psnr_minus_astra"] = r["psnr"] - twin["psnr"]
            rows.extend(astra)
            out.append({"angles": angles, "eta": eta, "size": size, "rows": rows})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, one repeat")
    args = parser.parse_args()
    out = results_path(RESULTS, RESULTS, args.quick)
    torch.set_num_threads(2)
    size = 128 if args.quick else 256
    repeats = 1 if args.quick else 3
    results: dict[str, Any] = {"machine": platform.platform(), "quick": args.quick}

    results["simulation"] = bench_simulation(size, repeats)
    print(f"\nSimulation, parallel2d {size}^2, 180 angles (median of {repeats})")
    print(
        f"{'phantom':14s} {'analytic s':>11s} {'our FP s':>9s} {'ratio':>7s} {'FP vs exact':>12s}"
    )
    for r in results["simulation"]:
        print(
            f"{r['phantom']:14s} {r['analytic_s']:11.3f} {r['projector_fp_s']:9.3f} "
            f"{r['ratio_to_fp']:7.1f} {r['projector_vs_analytic_rel_rms']:12.4f}"
        )

    results["noise"] = bench_noise(size // 2)
    print("\nNoise: requested vs measured")
    for r in results["noise"]:
        extra = f"  expected rms {r['expected_rms']:.4f}" if "expected_rms" in r else ""
        print(f"{r['kind']:9s} {r['requested']:>8g} -> {r['measured']:.4f}{extra}")

    results["io"] = bench_io(64 if args.quick else 128, 90 if args.quick else 180, repeats)
    io = results["io"]
    print(f"\nI/O, Data Exchange {io['shape']} float32 ({io['megabytes']:.0f} MB)")
    print(
        f"write {io['write_s']:.3f} s | load full {io['load_full_s']:.3f} s | 16-row slab "
        f"{io['load_slab16_s']:.3f} s ({io['slab_ratio_to_full']:.2f}x full) | inspect "
        f"{io['inspect_s']:.4f} s ({io['inspect_ratio_to_full']:.3f}x full)"
    )

    cases = [(30, 0.02)] if args.quick else [(30, 0.02), (180, 0.0)]
    results["pipelines"] = bench_pipelines(size, cases)
    for case in results["pipelines"]:
        print(f"\nPipelines, Shepp-Logan {size}^2, {case['angles']} angles, eta = {case['eta']}")
        print(
            f"{'algorithm':24s} {'PSNR':>7s} {'SSIM':>7s} {'time s':>8s} {'x fbp':>7s} {'x astra':>8s}"
        )
        for r in case["rows"]:
            ratio = f"{r['ratio_to_fbp']:7.1f}" if "ratio_to_fbp" in r else " " * 7
            vs = f"{r['ratio_to_astra']:8.2f}" if "ratio_to_astra" in r else " " * 8
            print(
                f"{r['algorithm']:24s} {r['psnr']:7.2f} {r['ssim']:7.3f} {r['seconds']:8.2f} {ratio} {vs}"
            )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
