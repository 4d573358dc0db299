"""SIREN reconstruction (paper C) beside SIRT and TV in the same run: Table 1, Tables 2-3, CPU time-to-quality.

Run from the repository root: ``python -m benchmarks.bench_siren [--quick] [--parts ...]``. Prints
tables and writes ``benchmarks/results/siren.json`` (rewritten after every finished case, so a
long run that is stopped keeps what it measured).

- Data (paper C §3.1): parallel beam, 30 angles over [0, π), one detector pixel per column
  (512 on 512², ``--size``), exact analytic line integrals of the phantoms' shapes
  (``ray_bundle`` + ``LabelledPhantom.line_integrals``, never a projector), relative Gaussian
  noise 0.02 (p + 0.02 e ||p|| / ||e||, seeded). Truth: the phantom rasterised with 4x4
  supersampling. Phantoms (Fig. 2 in spirit): ``two_materials`` (simple), ``fine_features``
  (thin bars and specks, like Phantom 2), ``foam``.
- Table 1: SIRT x100 (non-negative), TV (PDHG, 200 iterations; λ swept over 0.5, 1, 2 times
  the recon benchmark's noise rule and the best PSNR kept: an oracle-tuned baseline), SIREN with
  the ``fast`` preset at λ = 1e-4 (its default), 5e-4 (the paper's Table 1 value) and 0. PSNR/SSIM of the
  SIREN are recorded every 250 iterations with the wall time, giving the time and iterations to
  reach the target (PSNR >= TV + 1 dB and SSIM >= 0.93).
- Tables 2-3 (noise-free data, fine-structure phantom): width 32-512 at N = 256 and N = 64-1024 at
  width 128, B = 512 mid-point samples (the paper's forward model); time per iteration is the
  median of 3 timed iterations after a warm-up one (eager; compiled with --ablation-compiled); quality after a short fit
  (``--ablation-iterations``, lr 1e-3 cosine) since 4500 iterations per row do not fit this CPU.
- Capacity (``--parts capacity``): the same network fitted straight to the true image (no
  projections, no noise; ``fit_image``), the ceiling of what this network and step budget can
  reach, per ``--capacity-widths``.
- Objective (``--parts objective``): eq. 6 over every measured ray at the SIREN's own fit, at the
  truth and at the TV image (both represented by the same network), per case of
  ``OBJECTIVE_CASES``: whether the objective or the optimiser limits the fit.
- Times are medians on ``--threads`` torch threads (default 1: on this shared 2-core machine two
  threads oversubscribe); ratios are to SIRT measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from algorithms.geometry import Parallel2D, VolumeGrid
from algorithms.inr import PRESETS, FitSettings, SirenConfig, count_parameters, fit_siren
from algorithms.inr.fit import ray_regulariser
from algorithms.inr.network import Siren
from algorithms.inr.rays import make_ray_set, sample_points
from algorithms.metrics import psnr, ssim
from algorithms.operators.projector import make_projector
from algorithms.phantoms.labelled import LabelledPhantom
from algorithms.phantoms.materials import material_phantoms
from algorithms.rays import ray_bundle
from algorithms.recon import sirt, tv
from benchmarks.paths import results_path

RESULTS = Path(__file__).resolve().parent / "results" / "siren.json"
PHANTOMS = {"simple": "two_materials", "fine": "fine_features", "foam": "foam"}
PAPER_TABLE1 = {  # paper C Table 1, Phantom 2: (PSNR, SSIM)
    "sirt": (16.52, 0.468),
    "tv": (19.70, 0.764),
    "siren lam=0": (20.88, 0.820),
    "siren lam>0": (22.04, 0.933),
}
PAPER_TABLE2 = {32: (19.1, 0.827), 64: (21.2, 0.907), 128: (23.4, 0.953), 256: (23.6, 0.957)}
PAPER_TABLE2[512] = (21.5, 0.930)
PAPER_TABLE3 = {64: 0.031, 128: 0.065, 256: 0.110, 512: 0.293, 1024: 1.115}  # s/iter, GPU
TV_GAIN = 1.6  # benchmarks/bench_recon.py noise rule, tuned there on Shepp-Logan
TV_FACTORS = (
    0.25,
    0.5,
    1.0,
    2.0,
    4.0,
)  # TV's λ grid, multiples of the noise rule (oracle best kept)
LAMBDA = 5e-4


def geometry_for(n: int, angles: int = 30) -> Parallel2D:
    grid = VolumeGrid(shape=(n, n), voxel_size=(1.0, 1.0))
    thetas = tuple(np.linspace(0.0, np.pi, angles, endpoint=False))
    return Parallel2D(angles=thetas, volume=grid, det_count=n)


def simulate(phantom: LabelledPhantom, geometry: Parallel2D, eta: float, seed: int = 0):
    fitted = phantom.fitted_to(geometry.volume)
    clean = fitted.line_integrals(*ray_bundle(geometry))
    noisy = clean.copy()
    if eta > 0:
        e = np.random.default_rng(seed).standard_normal(clean.shape)
        noisy = clean + eta * e * np.linalg.norm(clean) / np.linalg.norm(e)
    return noisy.astype(np.float32), fitted.rasterize(geometry.volume, supersample=4)


def quality(image: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    return {"psnr": round(psnr(image, truth), 3), "ssim": round(ssim(image, truth), 4)}


def tv_rule(geometry: Parallel2D, data: np.ndarray, eta: float = 0.02) -> float:
    """TV's λ by the recon benchmark's noise rule (the centre of the oracle grid)."""
    rms = float(np.sqrt(np.mean(data.astype(np.float64) ** 2)))
    return TV_GAIN * math.sqrt(geometry.num_angles) * eta * rms


def run_baselines(
    geometry: Parallel2D,
    data: np.ndarray,
    truth: np.ndarray,
    factors: tuple[float, ...] = TV_FACTORS,
) -> list[dict]:
    op = make_projector(geometry)
    y = torch.as_tensor(data)
    rows = []
    start = time.perf_counter()
    image = sirt(op, y, 100).image.numpy()
    rows.append(
        {"method": "sirt x100", "seconds": time.perf_counter() - start} | quality(image, truth)
    )
    rule = tv_rule(geometry, data)
    best: dict[str, Any] | None = None
    for factor in factors:
        start = time.perf_counter()
        image = tv(op, y, rule * factor, iterations=200).image.numpy()
        row = {"method": f"tv lam={rule * factor:.3g}", "seconds": time.perf_counter() - start}
        row |= quality(image, truth)
        print(f"    {row}", flush=True)
        if best is None or row["psnr"] > best["psnr"]:
            best = row
    assert best is not None
    label = f"tv (best of {len(factors)} lambda) "
    rows.append(best | {"method": label + best["method"].split()[-1]})
    return rows


def run_siren(
    geometry: Parallel2D,
    data: np.ndarray,
    truth: np.ndarray,
    settings: FitSettings,
    label: str,
    every: int = 250,
    on_checkpoint: Callable[[list[dict[str, float]]], None] | None = None,
) -> dict[str, Any]:
    checkpoints: list[dict[str, float]] = []

    def on_report(state) -> bool:
        if state.iteration % every == 0 or state.iteration == state.iterations:
            image = state.estimate()
            point = {"iteration": state.iteration, "seconds": round(state.metrics["seconds"], 1)}
            checkpoints.append(point | quality(image, truth))
            print(f"    {label} {checkpoints[-1]}", flush=True)
            if on_checkpoint is not None:
                on_checkpoint(checkpoints)
        return False

    result = fit_siren(geometry, data, settings=settings, callback=on_report)
    image = result.function.sample()
    # Voxel means (2x2 points per pixel), the discretisation of the area-averaged truth raster.
    means = quality(result.function.sample(supersample=2), truth)
    return {
        "voxel_mean_psnr": means["psnr"],
        "voxel_mean_ssim": means["ssim"],
        "method": label,
        "seconds": result.seconds,
        "seconds_per_iteration": result.seconds_per_iteration,
        "iterations": result.iterations,
        "settings": settings.to_dict(),
        "checkpoints": checkpoints,
    } | quality(image, truth)


def time_to_target(row: dict[str, Any], tv_psnr: float) -> dict[str, Any] | None:
    for point in row.get("checkpoints", []):
        if point["psnr"] >= tv_psnr + 1.0 and point["ssim"] >= 0.93:
            return point
    return None


def time_per_iteration(
    width: int, samples: int, batch: int = 512, compiled: bool = False, timed: int = 3
) -> float:
    """Median seconds of one Adam step on B rays x N mid-point samples with the regulariser
    (after one warm-up step, two for a compiled step)."""
    geometry = geometry_for(512)
    rays = make_ray_set(geometry)
    torch.manual_seed(0)
    model = Siren(SirenConfig(width=width))
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    target = torch.rand(batch)

    def loss_fn(index: torch.Tensor) -> torch.Tensor:
        sub = rays.subset(index)
        points, delta = sample_points(sub, samples)
        values = model(points)
        data_term = torch.mean((values.sum(1) * delta - target) ** 2)
        return data_term + LAMBDA * ray_regulariser(values, delta, 1e-6).mean()

    step = torch.compile(loss_fn, dynamic=False) if compiled else loss_fn
    generator = torch.Generator().manual_seed(0)
    times = []
    warmup = 2 if compiled else 1
    for k in range(warmup + timed):
        index = torch.randint(0, rays.count, (batch,), generator=generator)
        start = time.perf_counter()
        loss = step(index)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        if k >= warmup:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


_OUTPUT = [RESULTS]


def save(results: dict[str, Any]) -> None:
    out = _OUTPUT[0]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.part")
    tmp.write_text(json.dumps(results, indent=2))
    tmp.replace(out)


def print_table(title: str, header: list[str], rows: list[list[Any]]) -> None:
    print(f"\n{title}")
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
    for line in [header, *rows]:
        print("  ".join(str(x).ljust(w) for x, w in zip(line, widths, strict=True)))


def part_table1(args: argparse.Namespace, results: dict[str, Any]) -> None:
    geometry = geometry_for(args.size)
    preset = PRESETS[args.preset]
    fast = replace(preset, iterations=args.iterations or preset.iterations)
    fast = replace(fast, compile=not args.eager)
    table = results.setdefault("table1", {})
    for key in args.phantoms:
        print(f"\n[table 1] {key} ({PHANTOMS[key]}) {args.size}^2", flush=True)
        data, truth = simulate(material_phantoms()[PHANTOMS[key]], geometry, 0.02)
        rows = [] if args.skip_baselines else run_baselines(geometry, data, truth)
        table[key] = {"rows": rows}
        save(results)
        for lam in args.lambdas:
            label = f"siren {args.preset} lam={lam:g}"

            def partial(points: list[dict[str, float]], label: str = label, key: str = key) -> None:
                table[key][f"partial {label}"] = list(points)
                save(results)

            row = run_siren(
                geometry, data, truth, replace(fast, lam=lam), label, on_checkpoint=partial
            )
            table[key].pop(f"partial {label}", None)
            rows.append(row)
            save(results)
        sirens = [r for r in rows if r["method"].startswith("siren")]
        if args.skip_baselines or not sirens:
            continue
        tv_psnr = rows[1]["psnr"]
        sirt_seconds = rows[0]["seconds"]
        for row in rows:
            row["time_ratio_to_sirt"] = round(row["seconds"] / sirt_seconds, 2)
        with_lam = [r for r in sirens if r["settings"]["lam"] > 0]
        without = [r for r in sirens if r["settings"]["lam"] == 0]
        best = max(with_lam or sirens, key=lambda r: r["psnr"])
        table[key]["target"] = {
            "tv_psnr_plus_1db": tv_psnr + 1.0,
            "best_siren": best["method"],
            "reached_at": time_to_target(best, tv_psnr),
            "siren_lam_ahead_of_lam0": (
                best["psnr"] > without[0]["psnr"] and best["ssim"] > without[0]["ssim"]
                if without and with_lam
                else None
            ),
        }
        save(results)
        print_table(
            f"Table 1, {key}: {args.size}^2, 30 angles, noise 0.02",
            ["method", "PSNR", "SSIM", "seconds", "x SIRT", "s/iter"],
            [
                [
                    r["method"],
                    r["psnr"],
                    r["ssim"],
                    round(r["seconds"], 1),
                    r["time_ratio_to_sirt"],
                    round(r.get("seconds_per_iteration", float("nan")), 4),
                ]
                for r in rows
            ],
        )


def part_ablation(args: argparse.Namespace, results: dict[str, Any]) -> None:
    abl = results.setdefault("ablation", {"width": [], "samples": []})
    geometry = geometry_for(args.ablation_size)
    data, truth = simulate(material_phantoms()["fine_features"], geometry, 0.0)
    lr = args.ablation_lr
    short = FitSettings(
        iterations=max(1, args.ablation_iterations),
        lam=1e-4,  # the paper's ablation value (§3.2)
        batch_size=512,
        learning_rate=lr,
        lr_schedule="cosine",
    )

    def rate(row: dict[str, Any]) -> float:
        return float(row.get("learning_rate", 1e-3))  # rows of earlier runs used 1e-3

    def weight(n: int) -> float:
        # --ablation-scale-lambda keeps lambda * N at the paper's 1e-4 * 256 (R grows about as N)
        return short.lam * 256 / n if args.ablation_scale_lambda else short.lam

    def same_run(row: dict[str, Any], n: int) -> bool:
        return rate(row) == lr and float(row.get("lambda", short.lam)) == weight(n)

    for kind, values in (("width", args.ablation_widths), ("samples", args.ablation_samples)):
        for value in values:
            width, n = (value, 256) if kind == "width" else (128, value)
            done = [
                r
                for r in abl["width"] + abl["samples"]
                if (r["width"], r["samples"]) == (width, n) and same_run(r, n)
            ]
            if done:  # resume a stopped run; the (128, 256) row serves both tables
                if done[0] not in abl[kind]:
                    abl[kind].append(done[0])
                continue
            print(f"\n[ablation] width {width} N {n} lr {lr:g}", flush=True)
            row: dict[str, Any] = {"width": width, "samples": n, "learning_rate": lr}
            row["lambda"] = weight(n)
            row["params"] = count_parameters(Siren(SirenConfig(width=width)))
            row["s_per_iter_eager"] = time_per_iteration(width, n)
            if args.ablation_compiled:
                row["s_per_iter_compiled"] = time_per_iteration(width, n, compiled=True)
            if args.ablation_iterations > 0 and (kind == "width" or n != 256):
                # more samples than twice the grid size resolve nothing more: such rows are
                # fitted with that cap, and a fit already run with the same (width, N) is reused
                n_fit = min(n, args.ablation_size * 2)
                same = [
                    r
                    for r in abl["width"] + abl["samples"]
                    if r["width"] == width and r.get("fit_samples") == n_fit and same_run(r, n_fit)
                ]
                if same:
                    row |= {k: same[0][k] for k in ("psnr", "ssim", "fit_samples", "fit_seconds")}
                else:
                    settings = replace(short, samples=n_fit, lam=weight(n_fit))
                    fitted = fit_siren(
                        geometry, data, network=SirenConfig(width=width), settings=settings
                    )
                    row |= quality(fitted.function.sample(), truth)
                    row["fit_samples"] = n_fit
                    row["fit_seconds"] = fitted.seconds
            print(f"    {row}", flush=True)
            abl[kind].append(row)
            save(results)
    w_rows = [
        [
            r["width"],
            r["params"],
            r.get("learning_rate", 1e-3),
            r.get("psnr", "-"),
            r.get("ssim", "-"),
            PAPER_TABLE2[r["width"]],
        ]
        for r in abl["width"]
    ]
    print_table(
        "Table 2 (width, N = 256)", ["width", "params", "lr", "PSNR", "SSIM", "paper"], w_rows
    )
    n_rows = [
        [
            r["samples"],
            round(r["s_per_iter_eager"], 3),
            round(r.get("s_per_iter_compiled", float("nan")), 3),
            PAPER_TABLE3[r["samples"]],
            r.get("lambda", 1e-4),
            r.get("psnr", "-"),
            r.get("ssim", "-"),
        ]
        for r in abl["samples"]
    ]
    print_table(
        "Table 3 (N, width 128, B = 512)",
        ["N", "s/iter CPU", "compiled", "paper GPU", "lambda", "PSNR", "SSIM"],
        n_rows,
    )


def part_compile(args: argparse.Namespace, results: dict[str, Any]) -> None:
    """Eager against torch.compile, back to back: the paper's step and the fast preset's."""
    rows = results.setdefault("compile", [])
    for samples, batch in ((256, 512), (48, 1024)):
        eager = time_per_iteration(128, samples, batch)
        compiled = time_per_iteration(128, samples, batch, compiled=True)
        rows.append(
            {"width": 128, "samples": samples, "batch": batch, "eager": eager, "compiled": compiled}
        )
        print(f"    {rows[-1]} speed-up {eager / compiled:.2f}", flush=True)
        save(results)


def fit_image(
    truth: np.ndarray,
    width: int,
    iterations: int,
    points: int,
    seed: int = 0,
    image: np.ndarray | None = None,
    value_scale: float | None = None,
) -> tuple[Siren, list[dict[str, float]]]:
    """The representation ceiling: the SIREN fitted straight to the true image (no projections).

    Pixel centres in (-1, 1)^2, ``points`` random pixels per Adam step at the fast preset's
    learning rate and cosine decay. Fitted without the output ReLU (regression on the zero
    background would otherwise kill its gradient) and scored with it, i.e. as the reconstruction
    network is used. What the network reaches here on noise-free, complete data bounds what the
    same network and step budget can reach from 30 noisy projections. ``image`` (default: the
    truth) is the picture fitted, ``value_scale`` the factor from it to the network's output
    (default 2 / max); the fitted network and the log (scored against ``truth``) are returned.
    """
    image = truth if image is None else image
    n = truth.shape[0]
    centres = (np.arange(n) + 0.5) / n * 2.0 - 1.0
    yy, xx = np.meshgrid(centres, centres, indexing="ij")
    coords = torch.as_tensor(np.stack([xx.ravel(), -yy.ravel()], axis=1), dtype=torch.float32)
    # Targets of order 1, as in the tomographic fit.
    scale = value_scale if value_scale is not None else 2.0 / float(np.max(image))
    target = torch.as_tensor(image.ravel() * scale, dtype=torch.float32)
    torch.manual_seed(seed)
    model = Siren(SirenConfig(in_features=2, width=width))
    fast = PRESETS["fast"]
    optimiser = torch.optim.Adam(model.parameters(), lr=fast.learning_rate)
    generator = torch.Generator().manual_seed(seed)

    def linear(x: torch.Tensor) -> torch.Tensor:
        return model.head(model.body(x)).squeeze(-1)

    def sampled() -> np.ndarray:
        with torch.no_grad():
            values = torch.cat([linear(c) for c in coords.split(65536)])
        return (torch.relu(values) / scale).numpy().reshape(n, n)

    points_log: list[dict[str, float]] = []
    start = time.perf_counter()
    for it in range(1, iterations + 1):
        cosine = 0.5 * (1.0 + math.cos(math.pi * (it - 1) / iterations))
        for group in optimiser.param_groups:
            group["lr"] = fast.learning_rate * (
                fast.lr_final_fraction + (1.0 - fast.lr_final_fraction) * cosine
            )
        index = torch.randint(0, coords.shape[0], (points,), generator=generator)
        loss = torch.mean((linear(coords[index]) - target[index]) ** 2)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        if it % 250 == 0 or it == iterations:
            point = {"iteration": it, "seconds": round(time.perf_counter() - start, 1)}
            points_log.append(point | quality(sampled(), truth))
            print(f"    width {width}: {points_log[-1]}", flush=True)
    return model, points_log


def part_capacity(args: argparse.Namespace, results: dict[str, Any]) -> None:
    """SIREN fitted to the true image: the best this network and budget can do (see fit_image)."""
    geometry = geometry_for(args.size)
    rows = results.setdefault("capacity", [])
    fast = PRESETS["fast"]
    for key in args.phantoms:
        fitted = material_phantoms()[PHANTOMS[key]].fitted_to(geometry.volume)
        truth = fitted.rasterize(geometry.volume, supersample=4)
        for width in args.capacity_widths:
            _, log = fit_image(
                truth, width, args.capacity_iterations, fast.batch_size * fast.samples
            )
            rows.append(
                {
                    "phantom": key,
                    "size": args.size,
                    "width": width,
                    "iterations": args.capacity_iterations,
                    "points_per_step": fast.batch_size * fast.samples,
                    "final": log[-1],
                    "checkpoints": log,
                }
            )
            save(results)


# Objective comparison cases (--parts objective): label, overrides of the fast preset.
OBJECTIVE_CASES: tuple[tuple[str, dict[str, Any]], ...] = (
    ("eq. 5 (p = 1/2), lambda = 1e-4 (fast default)", {}),
    ("eq. 5 (p = 1/2), lambda = 3e-5", {"lam": 3e-5}),
    (
        "p = 1 + 1024 random lines, lambda = 3e-5",
        {"regulariser_power": 1.0, "lam": 3e-5, "regulariser_lines": 1024},
    ),
)


@torch.no_grad()
def objective_value(
    model: Siren, rays: Any, target: torch.Tensor, lines: Any, settings: FitSettings
) -> dict[str, float]:
    """Eq. 6 over every measured ray (mid-point samples, no mini-batch), with the regulariser
    lines of ``settings`` represented by a fixed set of ``lines``, weighted as in a fit's step."""
    points, delta = sample_points(rays, settings.samples)
    values = model(points)
    data_term = float(torch.mean((values.sum(dim=1) * delta - target) ** 2))
    eps, power = settings.regulariser_eps, settings.regulariser_power
    reg = float(ray_regulariser(values, delta, eps, power).mean())
    if settings.regulariser_lines:
        line_points, line_delta = sample_points(lines, settings.samples)
        line_reg = float(ray_regulariser(model(line_points), line_delta, eps, power).mean())
        weight = settings.regulariser_lines / (settings.batch_size + settings.regulariser_lines)
        reg = (1.0 - weight) * reg + weight * line_reg
    return {"data": data_term, "regulariser": reg, "objective": data_term + settings.lam * reg}


def part_objective(args: argparse.Namespace, results: dict[str, Any]) -> None:
    """Is the fit limited by eq. 6 or by the optimiser? Eq. 6 at the SIREN's own fit against eq. 6
    at the truth and at the TV image, each represented by the same network (``fit_image``)."""
    from algorithms.inr.fit import data_value_scale, random_lines
    from algorithms.inr.rays import domain_half_extent, domain_scale

    geometry = geometry_for(args.size)
    rows = results.setdefault("objective", [])
    fast = PRESETS["fast"]
    for key in args.phantoms:
        data, truth = simulate(material_phantoms()[PHANTOMS[key]], geometry, 0.02)
        op = make_projector(geometry)
        tv_image = tv(op, torch.as_tensor(data), tv_rule(geometry, data), iterations=200)
        length, value = domain_scale(geometry.volume), data_value_scale(data)
        rays = make_ray_set(geometry, torch.device("cpu"))
        target = torch.as_tensor((data.astype(np.float64) / value).ravel(), dtype=torch.float32)
        half = domain_half_extent(geometry.volume) / length
        lines = random_lines(8192, half, torch.Generator().manual_seed(1), torch.device("cpu"))
        references = {}
        for name, image in (("truth", truth), ("tv", tv_image.image.numpy())):
            model, log = fit_image(truth, 128, 800, 16384, image=image, value_scale=length / value)
            references[name] = (model, log[-1])
        for label, overrides in OBJECTIVE_CASES:
            settings = replace(
                fast, iterations=args.objective_iterations, compile=False, **overrides
            )
            fitted = fit_siren(geometry, data, settings=settings)
            row: dict[str, Any] = {"phantom": key, "size": args.size, "case": label}
            row["settings"] = settings.to_dict()
            row["fit"] = objective_value(fitted.function.model, rays, target, lines, settings)
            row["fit"] |= quality(fitted.function.sample(), truth)
            for name, (model, scored) in references.items():
                row[name] = objective_value(model, rays, target, lines, settings) | {
                    "psnr": scored["psnr"],
                    "ssim": scored["ssim"],
                }
            rows.append(row)
            print(f"    {json.dumps(row)}", flush=True)
            save(results)
    print_table(
        "Eq. 6 at the fit, at the truth and at TV (each a SIREN; lower objective wins)",
        ["phantom", "case", "fit obj", "fit PSNR", "truth obj", "truth PSNR", "TV obj", "TV PSNR"],
        [
            [
                r["phantom"],
                r["case"],
                f"{r['fit']['objective']:.4g}",
                r["fit"]["psnr"],
                f"{r['truth']['objective']:.4g}",
                r["truth"]["psnr"],
                f"{r['tv']['objective']:.4g}",
                r["tv"]["psnr"],
            ]
            for r in rows
        ],
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="128^2, fine phantom, short fits")
    parser.add_argument("--parts", nargs="+", default=["table1", "ablation"])
    parser.add_argument("--phantoms", nargs="+", default=None, choices=sorted(PHANTOMS))
    parser.add_argument("--size", type=int, default=None)
    parser.add_argument("--iterations", type=int, default=None, help="override the preset")
    parser.add_argument(
        "--preset", default="fast", choices=sorted(PRESETS), help="fit settings of Table 1"
    )
    parser.add_argument("--eager", action="store_true", help="no torch.compile in Table 1")
    parser.add_argument("--lambdas", nargs="*", type=float, default=[1e-4, LAMBDA, 0.0])
    parser.add_argument("--skip-baselines", action="store_true", help="SIREN rows only")
    parser.add_argument("--ablation-size", type=int, default=None)
    parser.add_argument("--ablation-iterations", type=int, default=None)
    parser.add_argument("--ablation-compiled", action="store_true")
    parser.add_argument("--ablation-widths", nargs="*", type=int, default=[32, 64, 128, 256, 512])
    parser.add_argument(
        "--ablation-samples", nargs="*", type=int, default=[64, 128, 256, 512, 1024]
    )
    parser.add_argument("--ablation-lr", type=float, default=1e-3, help="Adam step of the fits")
    parser.add_argument("--ablation-scale-lambda", action="store_true", help="lambda * N fixed")
    parser.add_argument("--capacity-widths", nargs="+", type=int, default=[128])
    parser.add_argument("--capacity-iterations", type=int, default=1500)
    parser.add_argument("--objective-iterations", type=int, default=400)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--results", type=Path, default=RESULTS, help="JSON file to (re)write")
    args = parser.parse_args(argv)
    args.results = results_path(args.results, RESULTS, args.quick)
    _OUTPUT[0] = args.results
    args.size = args.size or (128 if args.quick else 512)
    args.phantoms = args.phantoms or (["fine"] if args.quick else ["fine", "simple", "foam"])
    args.ablation_size = args.ablation_size or (64 if args.quick else 128)
    if args.ablation_iterations is None:
        args.ablation_iterations = 0 if args.quick else 600
    if args.quick and args.iterations is None:
        args.iterations = 750
    torch.set_num_threads(args.threads)
    results: dict[str, Any] = {}
    if args.results.exists():
        results = json.loads(args.results.read_text())
    results["machine"] = {
        "platform": platform.platform(),
        "processor": platform.processor(),
        "torch": torch.__version__,
        "threads": args.threads,
    }
    results["paper"] = {"table1_phantom2": PAPER_TABLE1, "table2": PAPER_TABLE2}
    results["paper"]["table3_gpu_s_per_iter"] = PAPER_TABLE3
    results["args"] = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    if "table1" in args.parts:
        part_table1(args, results)
    if "ablation" in args.parts:
        part_ablation(args, results)
    if "compile" in args.parts:
        part_compile(args, results)
    if "capacity" in args.parts:
        part_capacity(args, results)
    if "objective" in args.parts:
        part_objective(args, results)
    save(results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
