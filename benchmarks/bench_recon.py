"""Classic reconstruction quality and speed beside ASTRA (CPU) and scikit-image, in the same run.

Run from the repository root: ``python -m benchmarks.bench_recon [--quick]``. Prints a table
(algorithm x phantom x angles x noise -> PSNR, SSIM, median time) and writes
``benchmarks/results/recon.json``.

- Data: exact analytic line integrals of the phantoms' shapes (``ray_bundle`` +
  ``LabelledPhantom.line_integrals``), never our projector; relative Gaussian noise
  eta = ||e|| / ||p|| (thesis), seeded. Truth: the phantom rasterised with 4x4 supersampling.
- Grid: algorithm x {Shepp-Logan, foam} x angles {180, 30, 12} x eta {0, 0.01, 0.03} on 128^2
  (64^2 with --quick), plus the two "done-when" cases on 256^2: Shepp-Logan, 180 angles,
  noise-free; and 30 angles, eta = 0.02.
- Ours: FBP (ram-lak and hann), SIRT x100, CGLS x20, SART one sweep (random order), TV (PDHG, 200
  iterations, lambda from the noise rule below). ASTRA 2D CPU ('linear' projector): FBP, SIRT x100
  (MinConstraint 0 like ours), CGLS x20, SART one sweep in random order. scikit-image: iradon
  (ramp, hann) and iradon_sart (one sweep); scikit-image rotates about pixel N//2, so its rows use
  an odd (N+1) detector and output grid, whose centre matches ours, with their own truth raster.
- TV weight: lambda = 1.6 * sqrt(angles) * max(eta, 0.005) * rms(y), i.e. proportional to the
  per-pixel noise of A^T e; the gain 1.6 was tuned once on Shepp-Logan 256^2, 30 angles, eta 0.02
  (lambda in {0.01, 0.02, 0.03, 0.05, 0.1, 0.3} -> PSNR best at 0.05), and kept for every case.
- Times: medians of 3 warm runs after a discarded first run; a single cold run (caches and set-up
  included, e.g. SART's subset operators) when that first run exceeds 2 s. Torch
  and numba on ``--threads`` threads (default 1: on this shared 2-core machine, two threads made
  small torch ops ~50x slower through oversubscription; ASTRA's CPU code is single-threaded).
  Ratios to ASTRA are measured in the same run.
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

import numba
import numpy as np
import torch

from algorithms import _astra
from algorithms.geometry import Parallel2D, VolumeGrid
from algorithms.metrics import psnr, ssim
from algorithms.operators.projector import make_projector
from algorithms.phantoms.analytic import Ellipse, line_integrals, rasterize
from algorithms.phantoms.labelled import LabelledPhantom
from algorithms.phantoms.materials import material_phantoms
from algorithms.phantoms.shepp_logan import shepp_logan_phantom
from algorithms.rays import ray_bundle
from algorithms.recon import cgls, fbp, sart, sirt, tv
from benchmarks.paths import results_path

RESULTS = Path(__file__).resolve().parent / "results" / "recon.json"
TV_GAIN = 1.6
TV_ITERATIONS = 200


def median_time(fn: Callable[[], Any], repeats: int = 3) -> tuple[Any, float]:
    """(result, seconds): a single cold run when it takes over 2 s (caches included), else the
    median of ``repeats`` warm runs after discarding the first."""
    start = time.perf_counter()
    out = fn()
    first = time.perf_counter() - start
    if first >= 2.0:
        return out, first
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return out, statistics.median(times)


def _geometry(n: int, angles: int, det: int | None = None) -> Parallel2D:
    grid = VolumeGrid(shape=(n, n), voxel_size=(1.0, 1.0))
    thetas = tuple(np.linspace(0.0, np.pi, angles, endpoint=False))
    return Parallel2D(angles=thetas, volume=grid, det_count=det or n)


def _noisy(clean: np.ndarray, eta: float, seed: int) -> np.ndarray:
    if eta == 0:
        return clean.astype(np.float32)
    e = np.random.default_rng(seed).standard_normal(clean.shape)
    return (clean + eta * np.linalg.norm(clean) / np.linalg.norm(e) * e).astype(np.float32)


def tv_weight(y: np.ndarray, angles: int, eta: float) -> float:
    """The benchmark's TV weight rule (see the module docstring)."""
    return TV_GAIN * math.sqrt(angles) * max(eta, 0.005) * float(np.sqrt(np.mean(y**2)))


def _warm_up() -> None:
    """Load the numba kernels (JIT or disk cache) before anything is timed."""
    tiny = _geometry(16, 8)
    fbp(tiny, np.zeros(tiny.data_shape, dtype=np.float32))


def _skimage_theta_sign() -> float:
    """+1 or -1: which skimage angle direction matches ours (checked on an off-centre disk)."""
    from skimage.transform import iradon

    n = 33
    geometry = _geometry(n, 60, det=n)
    disk = [Ellipse(center=(6.0, 3.0), axes=(4.0, 4.0), value=1.0)]
    sino = line_integrals(disk, *ray_bundle(geometry))
    truth = rasterize(disk, geometry.volume)
    deg = np.degrees(geometry.angles_array())
    errors = {}
    for sign in (1.0, -1.0):
        image = iradon(sino.T, theta=sign * deg, filter_name="ramp", output_size=n)
        errors[sign] = float(np.abs(image - truth).mean())
    return min(errors, key=errors.__getitem__)


def run_case(
    phantom: LabelledPhantom,
    phantom_name: str,
    n: int,
    angles: int,
    eta: float,
    seed: int,
    theta_sign: float,
    with_astra: bool,
) -> list[dict[str, Any]]:
    from skimage.transform import iradon, iradon_sart

    geometry = _geometry(n, angles)
    fitted = phantom.fitted_to(geometry.volume)
    truth = fitted.rasterize(geometry.volume, supersample=4)
    clean = fitted.line_integrals(*ray_bundle(geometry))
    y_np = _noisy(clean, eta, seed)
    y = torch.from_numpy(y_np)
    make_projector(geometry).forward(torch.zeros(geometry.volume.shape))  # build the matrix once
    rows: list[dict[str, Any]] = []

    def record(
        library: str, algorithm: str, fn: Callable[[], Any], ref: np.ndarray = truth
    ) -> None:
        image, seconds = median_time(fn)
        image = np.asarray(image.numpy() if isinstance(image, torch.Tensor) else image)
        rows.append(
            {
                "phantom": phantom_name,
                "n": n,
                "angles": angles,
                "eta": eta,
                "library": library,
                "algorithm": algorithm,
                "psnr": round(psnr(image, ref), 3),
                "ssim": round(ssim(image, ref), 4),
                "seconds": round(seconds, 4),
            }
        )

    lam = tv_weight(y_np, angles, eta)
    record("tomoseg", "fbp ram-lak", lambda: fbp(geometry, y))
    record("tomoseg", "fbp hann", lambda: fbp(geometry, y, filter="hann"))
    record("tomoseg", "sirt x100", lambda: sirt(make_projector(geometry), y, 100).image)
    record("tomoseg", "cgls x20", lambda: cgls(make_projector(geometry), y, 20).image)
    record("tomoseg", "sart 1 sweep random", lambda: sart(make_projector(geometry), y, 1).image)
    record(
        "tomoseg",
        f"tv lam={lam:.3g} x{TV_ITERATIONS}",
        lambda: tv(make_projector(geometry), y, lam, iterations=TV_ITERATIONS).image,
    )
    if with_astra:
        record("astra", "fbp ram-lak", lambda: _astra.reconstruct_2d(geometry, y_np, "FBP"))
        record(
            "astra",
            "fbp hann",
            lambda: _astra.reconstruct_2d(geometry, y_np, "FBP", options={"FilterType": "hann"}),
        )
        record(
            "astra",
            "sirt x100",
            lambda: _astra.reconstruct_2d(
                geometry, y_np, "SIRT", iterations=100, options={"MinConstraint": 0.0}
            ),
        )
        record(
            "astra",
            "cgls x20",
            lambda: _astra.reconstruct_2d(geometry, y_np, "CGLS", iterations=20),
        )
        record(
            "astra",
            "sart 1 sweep random",
            lambda: _astra.reconstruct_2d(
                geometry,
                y_np,
                "SART",
                iterations=angles,
                options={"MinConstraint": 0.0, "ProjectionOrder": "random"},
            ),
        )
    # scikit-image on an odd grid whose centre pixel is the rotation axis (see the docstring)
    odd = _geometry(n + 1, angles, det=n + 1)
    odd_fitted = phantom.fitted_to(geometry.volume)  # same physical phantom
    odd_truth = odd_fitted.rasterize(odd.volume, supersample=4)
    odd_y = _noisy(odd_fitted.line_integrals(*ray_bundle(odd)), eta, seed).astype(np.float64)
    deg = theta_sign * np.degrees(odd.angles_array())
    record(
        "scikit-image",
        "iradon ramp",
        lambda: iradon(odd_y.T, theta=deg, filter_name="ramp", output_size=n + 1),
        odd_truth,
    )
    record(
        "scikit-image",
        "iradon hann",
        lambda: iradon(odd_y.T, theta=deg, filter_name="hann", output_size=n + 1),
        odd_truth,
    )
    record(
        "scikit-image", "iradon_sart 1 sweep", lambda: iradon_sart(odd_y.T, theta=deg), odd_truth
    )
    return rows


def _print(rows: list[dict[str, Any]]) -> None:
    header = f"{'phantom':12s} {'n':>4s} {'ang':>4s} {'eta':>5s} {'library':13s} {'algorithm':26s} {'PSNR':>7s} {'SSIM':>6s} {'time s':>8s}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['phantom']:12s} {r['n']:4d} {r['angles']:4d} {r['eta']:5.2f} {r['library']:13s} "
            f"{r['algorithm']:26s} {r['psnr']:7.2f} {r['ssim']:6.3f} {r['seconds']:8.3f}"
        )


def _ratio(rows: list[dict[str, Any]], algorithm: str) -> float | None:
    ours = [r["seconds"] for r in rows if r["library"] == "tomoseg" and r["algorithm"] == algorithm]
    theirs = [r["seconds"] for r in rows if r["library"] == "astra" and r["algorithm"] == algorithm]
    if not ours or not theirs:
        return None
    return round(statistics.median(o / t for o, t in zip(ours, theirs, strict=True)), 3)


def _targets(rows: list[dict[str, Any]]) -> dict[str, Any]:
    largest = max((r["n"] for r in rows if r["phantom"] == "shepp_logan"), default=0)

    def pick(angles: int, eta: float, library: str, prefix: str) -> dict[str, Any] | None:
        for r in rows:
            if (
                r["n"] == largest
                and r["phantom"] == "shepp_logan"
                and r["angles"] == angles
                and r["eta"] == eta
                and r["library"] == library
                and r["algorithm"].startswith(prefix)
            ):
                return r
        return None

    out: dict[str, Any] = {}
    ours, theirs = pick(180, 0.0, "tomoseg", "fbp ram-lak"), pick(180, 0.0, "astra", "fbp ram-lak")
    if ours and theirs:
        out["fbp_180_noise_free_psnr_minus_astra_db"] = round(ours["psnr"] - theirs["psnr"], 3)
    tv_row = pick(30, 0.02, "tomoseg", "tv")
    if tv_row:
        others = [pick(30, 0.02, "tomoseg", a) for a in ("fbp ram-lak", "fbp hann", "sirt", "cgls")]
        out["tv_30_eta002_beats_fbp_sirt_cgls"] = all(
            o is not None and tv_row["psnr"] > o["psnr"] and tv_row["ssim"] > o["ssim"]
            for o in others
        )
    return out


def _summary(
    rows: list[dict[str, Any]], args: argparse.Namespace, extra: dict[str, Any]
) -> dict[str, Any]:
    return {
        "machine": platform.platform(),
        "threads": args.threads,
        **extra,
        "tv_gain": TV_GAIN,
        "time_ratio_to_astra": {
            name: _ratio(rows, name)
            for name in ("fbp ram-lak", "fbp hann", "sirt x100", "cgls x20", "sart 1 sweep random")
        },
        "targets": _targets(rows),
        "rows": rows,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="64^2 grid subset and one target case")
    parser.add_argument("--threads", type=int, default=1, help="torch/numba threads (default 1)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    args.out = results_path(args.out, RESULTS, args.quick)
    torch.set_num_threads(args.threads)
    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    with_astra = _astra.astra_available()
    _warm_up()
    theta_sign = _skimage_theta_sign()
    phantoms = {"shepp_logan": shepp_logan_phantom(), "foam": material_phantoms()["foam"]}

    if args.quick:
        grid_cases = [(p, 64, a, e) for p in phantoms for a in (30, 12) for e in (0.0, 0.03)]
        targets = [("shepp_logan", 128, 30, 0.02)]
    else:
        grid_cases = [
            (p, 128, a, e) for p in phantoms for a in (180, 30, 12) for e in (0.0, 0.01, 0.03)
        ]
        targets = [("shepp_logan", 256, 180, 0.0), ("shepp_logan", 256, 30, 0.02)]
    rows: list[dict[str, Any]] = []
    started = time.perf_counter()
    for k, (name, n, angles, eta) in enumerate(targets + grid_cases):
        case_rows = run_case(phantoms[name], name, n, angles, eta, 1000 + k, theta_sign, with_astra)
        _print(case_rows)
        print(flush=True)
        rows.extend(case_rows)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(_summary(rows, args, {"partial": True}), indent=2))

    result = _summary(
        rows,
        args,
        {
            "astra": with_astra,
            "skimage_theta_sign": theta_sign,
            "wall_seconds": round(time.perf_counter() - started, 1),
        },
    )
    print("time ratio to ASTRA (median over cases):", result["time_ratio_to_astra"])
    print("targets:", result["targets"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
