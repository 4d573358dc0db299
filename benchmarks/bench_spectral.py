"""Spectral benchmark: correlation per method and projections, noisy-bin robustness, SIMCAD classification, speed.

Run ``python -m benchmarks.bench_spectral [--quick]`` from the repository root; prints tables and
writes ``benchmarks/results/spectral.json``. Data are exact line integrals of rod phantoms
(paper D Tables 2/3 materials, xraydb LACs over 15 bins 33.2-132.4 keV) with Gaussian noise of
absolute sigma on the line integrals; reconstructions use the foundation's Joseph projector.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from algorithms.spectral.joint import (
    correlation_per_bin,
    default_iterations,
    lcurve_corner,
    make_spectral_operators,
    objective_terms,
    reconstruct_bins,
)
from algorithms.spectral.library import build_library
from algorithms.spectral.materials import bin_centers, per_cm_factor
from algorithms.spectral.phantoms import (
    SpectralPhantom,
    add_noise,
    calibration_phantoms,
    rod_references,
    test_phantoms,
)
from algorithms.spectral.screening import (
    RefitInputs,
    calibrate_scans,
    classify_scan,
    reconstruct_scan,
)
from benchmarks.paths import results_path

RESULTS = Path(__file__).parent / "results" / "spectral.json"
LAMBDAS = {"linf_vtv": [0.1, 0.3, 1.0], "tnv": [1.0, 3.0, 10.0], "tv": [3.0, 10.0, 30.0]}
PAPER_CLASSIFICATION = {  # paper D §3.6, 7 projections: mean |deviation| % (rho_e, Zeff)
    "linf_vtv": (3.5, 2.4),
    "tnv": (3.4, 3.1),
    "tv": (3.8, 4.2),
    "sirt": (13.9, 3.0),
}
NOISY_BINS_KEV = (48.7, 101.6)


def _scaled(ph: SpectralPhantom, size: int) -> SpectralPhantom:
    """The same physical phantom (128 mm field) on a ``size`` grid."""
    return SpectralPhantom(rods=ph.rods, size=size, voxel_size=128.0 / size)


def _phantom_set(kind: str, size: int) -> list[SpectralPhantom]:
    radius = 18.0 * size / 256
    maker = calibration_phantoms if kind == "calibration" else test_phantoms
    return [_scaled(p, size) for p in maker(size, radius)]


def _recon(ph, n_proj, method, lam, iterations, sigma, seed, bin_sigma=None, tol=0.0):
    geometry = ph.geometry(n_proj)
    projector, gradient = make_spectral_operators(geometry)
    data = add_noise(ph.sinograms(geometry), sigma=sigma, bin_sigma=bin_sigma, seed=seed)
    p = torch.tensor(data, dtype=torch.float32)
    start = time.perf_counter()
    res = reconstruct_bins(
        projector, gradient, p, method=method, lam=lam, iterations=iterations, tol=tol
    )
    seconds = time.perf_counter() - start
    return res, seconds, (projector, gradient, p)


def _iters(method: str, n_proj: int, cap: int | None) -> int:
    n = default_iterations(method, n_proj)
    return n if cap is None else min(n, cap)


METHODS_RUN = ["sirt", "tv", "tnv", "linf_vtv"]
ESTIMATOR = "refit"  # --estimator: region LACs refitted to the data, or eroded means
SPEED_TOL = 2e-3  # the screening setting: tol of reconstruct_scan's default (docs/spectral.md)
TOL = 0.0  # --tol: PDHG stopping tolerance of quality/classification (0: run the iterations)
SINGLE_LAMBDA: dict[str, float] | None = None  # --grid single: only these lambdas


def quality(size: int, projections: list[int], cap: int | None, sigma: float) -> dict[str, Any]:
    """Mean correlation over bins per method at its best lambda, and the L-curve's pick."""
    ph = _phantom_set("test", size)[0]
    truth = ph.image()
    out: dict[str, Any] = {}
    for n_proj in projections:
        row: dict[str, Any] = {}
        for method in METHODS_RUN:
            lams = [1.0] if method == "sirt" else LAMBDAS[method]
            if SINGLE_LAMBDA is not None:
                lams = [SINGLE_LAMBDA[method]]
            sweep = []
            for lam in lams:
                it = _iters(method, n_proj, cap)
                res, secs, (op, grad, p) = _recon(
                    ph, n_proj, method, lam, it, sigma, seed=n_proj, tol=TOL
                )
                cc = float(correlation_per_bin(res.image, truth).mean())
                r_norm, reg = objective_terms(op, grad, res.image, p, method)
                sweep.append(
                    {
                        "lambda": lam,
                        "cc": cc,
                        "residual_norm": r_norm,
                        "reg_norm": reg,
                        "seconds": secs,
                        "iterations": res.iterations,
                    }
                )
                print(
                    f"  quality {n_proj:3d} proj {method:9s} lambda {lam:6.2f}: r = {cc:.4f} ({secs:.1f} s)",
                    flush=True,
                )
            best = max(sweep, key=lambda s: s["cc"])
            corner = None
            if len(sweep) >= 3:
                k = lcurve_corner(
                    [s["residual_norm"] for s in sweep], [s["reg_norm"] for s in sweep]
                )
                corner = sweep[k]["lambda"]
            row[method] = {
                "best_lambda": best["lambda"],
                "cc": best["cc"],
                "lcurve_lambda": corner,
                "sweep": sweep,
            }
        out[str(n_proj)] = row
    return out


def noisy_bins(
    size: int, n_proj: int, cap: int | None, lam: dict[str, float], sigma_bad: float
) -> dict[str, Any]:
    """Paper D §3.4: large sigma on the 48.7 and 101.6 keV bins; per-bin correlation TV vs joint."""
    ph = _phantom_set("test", size)[0]
    truth = ph.image()
    centres = bin_centers(ph.edges_kev)
    bad = [int(np.argmin(np.abs(centres - e))) for e in NOISY_BINS_KEV]
    out: dict[str, Any] = {"bins": bad, "sigma": sigma_bad}
    for method in [m for m in ["tv", "tnv", "linf_vtv"] if m in METHODS_RUN]:
        it = _iters(method, n_proj, cap)
        res, _, _ = _recon(
            ph,
            n_proj,
            method,
            lam[method],
            it,
            0.05,
            seed=7,
            bin_sigma={b: sigma_bad for b in bad},
            tol=TOL,
        )
        cc = correlation_per_bin(res.image, truth)
        out[method] = {
            "lambda": lam[method],
            "cc_per_bin": [float(v) for v in cc],
            "cc_noisy_bins": [float(cc[b]) for b in bad],
        }
        print(
            f"  noisy bins {method:9s}: r at {NOISY_BINS_KEV} keV = {[round(float(cc[b]), 4) for b in bad]}",
            flush=True,
        )
    return out


def classification(
    size: int, n_proj: int, cap: int | None, lam: dict[str, float], sigma: float
) -> dict[str, Any]:
    """Calibrate on the Table 2 rods, classify the Table 3 rods (held out), per method."""
    library, rules = build_library()
    cal_set, test_set = _phantom_set("calibration", size), _phantom_set("test", size)
    factor = per_cm_factor("mm")
    out: dict[str, Any] = {}
    for method in METHODS_RUN:
        it = _iters(method, n_proj, cap)
        scans, refits = [], []
        for k, ph in enumerate(cal_set):
            res, _, (op, _, p) = _recon(
                ph, n_proj, method, lam.get(method, 1.0), it, sigma, seed=100 + k, tol=TOL
            )
            scans.append((res.image.numpy() * factor, rod_references(ph)))
            refits.append(RefitInputs(op, p.numpy(), factor))
        edges = cal_set[0].edges_kev
        cal = calibrate_scans(
            scans,
            bin_centers(edges),
            energy_edges_kev=edges,
            refits=refits if ESTIMATOR == "refit" else None,
        )
        rows = []
        for k, ph in enumerate(test_set):
            res, _, (op, _, p) = _recon(
                ph, n_proj, method, lam.get(method, 1.0), it, sigma, seed=200 + k, tol=TOL
            )
            refit = RefitInputs(op, p.numpy(), factor) if ESTIMATOR == "refit" else None
            regions, _, _ = classify_scan(
                res.image.numpy() * factor, cal, library, rules, refit=refit
            )
            for rod in ph.rods:
                near = min(
                    regions,
                    key=lambda r: np.hypot(
                        r["centroid"][0] - rod.center[0], r["centroid"][1] - rod.center[1]
                    ),
                    default=None,
                )
                ok = (
                    near is not None
                    and np.hypot(
                        near["centroid"][0] - rod.center[0], near["centroid"][1] - rod.center[1]
                    )
                    < rod.radius / 2
                )
                rho_ref, z_ref = rod.material.rho_e(), rod.material.z_eff(cal.zeff_exponent)
                if ok and near is not None and near["rho_e"]["value"] and near["z_eff"]["value"]:
                    d_rho = 100 * (near["rho_e"]["value"] / rho_ref - 1)
                    d_z = 100 * (near["z_eff"]["value"] / z_ref - 1)
                    match = near["match"]["material"]
                else:
                    d_rho = d_z = float("nan")
                    match = None
                rows.append(
                    {
                        "material": rod.material.name,
                        "rho_e_ref": rho_ref,
                        "z_eff_ref": z_ref,
                        "d_rho_pct": d_rho,
                        "d_z_pct": d_z,
                        "match": match,
                    }
                )
        d_rho = [abs(r["d_rho_pct"]) for r in rows if np.isfinite(r["d_rho_pct"])]
        d_z = [abs(r["d_z_pct"]) for r in rows if np.isfinite(r["d_z_pct"])]
        out[method] = {
            "lambda": lam.get(method, 1.0),
            "iterations": it,
            "n": cal.n,
            "zeff_exponent": cal.zeff_exponent,
            "mean_abs_d_rho_pct": float(np.mean(d_rho)) if d_rho else None,
            "mean_abs_d_z_pct": float(np.mean(d_z)) if d_z else None,
            "found": len(d_rho),
            "materials": rows,
        }
        print(
            f"  classification {method:9s}: |d rho_e| {_pct(out[method]['mean_abs_d_rho_pct'])}  |d Zeff| {_pct(out[method]['mean_abs_d_z_pct'])}  ({len(d_rho)}/{len(rows)} found)",
            flush=True,
        )
    return out


def _end_to_end(
    ph: SpectralPhantom, data: np.ndarray, cal: Any, method: str, lam: float, tol: float
) -> dict[str, Any]:
    """One bag slice, sinograms -> decision: reconstruct_scan + classify_scan (refit)."""
    library, rules = build_library()
    geometry = ph.geometry(data.shape[1])
    factor = per_cm_factor("mm")
    t0 = time.perf_counter()
    images, res = reconstruct_scan(data, geometry, method=method, lam=lam, tol=tol)
    t1 = time.perf_counter()
    projector, _ = make_spectral_operators(geometry)
    refit = RefitInputs(projector, data, factor) if ESTIMATOR == "refit" else None
    _, decision, _ = classify_scan(images * factor, cal, library, rules, refit=refit)
    t2 = time.perf_counter()
    cc = float(correlation_per_bin(images, ph.image()).mean())
    return {
        "seconds": t2 - t0,
        "reconstruct_s": t1 - t0,
        "classify_s": t2 - t1,
        "iterations": res.iterations,
        "cc": cc,
        "decision": decision["decision"],
    }


def speed(
    size: int, n_proj: int, lam: dict[str, float], tol: float, repeats: int
) -> dict[str, Any]:
    """End to end at ``size`` (cold: first bag of the process; warm: a screening line's steady
    state), and per iteration / to convergence for SIRT, TNV and L-inf VTV (fused engine), with
    the generic engine's L-inf VTV iteration as the baseline of the same run."""
    from algorithms.operators._sparse import clear_matrix_cache
    from algorithms.spectral.simcad import Reference, calibrate

    ph = _phantom_set("test", size)[0]
    edges = ph.edges_kev
    refs = [
        Reference(
            r.material.name, r.material.composition, r.material.density, r.material.lac(edges)
        )
        for ph_c in _phantom_set("calibration", 32)
        for r in ph_c.rods
    ]
    cal = calibrate(refs, bin_centers(edges))
    geometry = ph.geometry(n_proj)
    data = add_noise(ph.sinograms(geometry), sigma=0.05, seed=11).astype(np.float32)
    out: dict[str, Any] = {
        "size": size,
        "projections": n_proj,
        "tol": tol,
        "threads": torch.get_num_threads(),
    }
    from algorithms.spectral import fastpdhg

    # cold = the first bag of a process: system matrix built, kernels loaded from numba's cache
    # (only when no other section ran before in this process; recorded as jit_loaded_before)
    out["jit_loaded_before"] = bool(fastpdhg.primal.signatures)
    clear_matrix_cache()
    cold = _end_to_end(ph, data, cal, "linf_vtv", lam["linf_vtv"], tol)
    warm = [_end_to_end(ph, data, cal, "linf_vtv", lam["linf_vtv"], tol) for _ in range(repeats)]
    out["end_to_end_cold"] = cold
    out["end_to_end_warm"] = min(warm, key=lambda r: r["seconds"])
    print(
        f"  end to end {size}^2, {n_proj} projections, tol {tol}: cold {cold['seconds']:.2f} s, "
        f"warm {out['end_to_end_warm']['seconds']:.2f} s ({out['end_to_end_warm']['iterations']} "
        f"iterations, r = {out['end_to_end_warm']['cc']:.4f}, {out['end_to_end_warm']['decision']})",
        flush=True,
    )
    projector, gradient = make_spectral_operators(geometry)
    p = torch.from_numpy(data)

    def timed(method: str, iterations: int, stop_tol: float, **kw: Any) -> tuple[Any, float]:
        t0 = time.perf_counter()
        res = reconstruct_bins(
            projector,
            gradient,
            p,
            method=method,
            lam=lam.get(method, 1.0),
            iterations=iterations,
            tol=stop_tol,
            **kw,
        )
        return res, time.perf_counter() - t0

    for method in ["sirt", "tnv", "linf_vtv"]:
        row: dict[str, Any] = {}
        res, seconds = timed(method, 20, 0.0)
        row["per_iteration_s"] = seconds / res.iterations
        res, row["conv_seconds"] = timed(
            method, _iters(method, n_proj, None) if method == "sirt" else 2000, tol
        )
        row["conv_iterations"] = res.iterations
        row["conv_cc"] = float(correlation_per_bin(res.image, ph.image()).mean())
        out[method] = row
        print(
            f"  {method:9s}: {row['per_iteration_s'] * 1e3:.1f} ms/iteration; to tol {tol}: "
            f"{row['conv_iterations']} iterations, {row['conv_seconds']:.2f} s, r = {row['conv_cc']:.4f}",
            flush=True,
        )
    res, seconds = timed("linf_vtv", 5, 0.0, engine="generic")
    out["generic_linf_vtv_per_iteration_s"] = seconds / res.iterations
    out["linf_vtv_vs_tnv_per_iteration"] = (
        out["linf_vtv"]["per_iteration_s"] / out["tnv"]["per_iteration_s"]
    )
    out["linf_vtv_vs_tnv_to_convergence"] = (
        out["linf_vtv"]["conv_seconds"] / out["tnv"]["conv_seconds"]
    )
    out["fused_speedup_per_iteration"] = (
        out["generic_linf_vtv_per_iteration_s"] / out["linf_vtv"]["per_iteration_s"]
    )
    print(
        f"  generic engine L-inf VTV {out['generic_linf_vtv_per_iteration_s'] * 1e3:.0f} ms/iteration "
        f"({out['fused_speedup_per_iteration']:.1f}x the fused one)",
        flush=True,
    )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="64 px, 100 iterations, fewer cases")
    parser.add_argument(
        "--size", type=int, default=None, help="grid size of quality/classification"
    )
    parser.add_argument(
        "--cap", type=int, default=None, help="cap on the iterations (default Table 1)"
    )
    parser.add_argument("--speed-size", type=int, default=256)
    parser.add_argument("--threads", type=int, default=2, help="CPU threads (torch and numba)")
    parser.add_argument("--methods", default="sirt,tv,tnv,linf_vtv", help="comma list of methods")
    parser.add_argument(
        "--grid", choices=["sweep", "single"], default="sweep", help="lambda sweep or one lambda"
    )
    parser.add_argument(
        "--estimator", choices=["refit", "mean"], default="refit", help="region LAC estimator"
    )
    parser.add_argument(
        "--tol", type=float, default=0.0, help="PDHG tolerance (quality/noisy/classification)"
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help="results JSON path")
    parser.add_argument(
        "--lambdas",
        type=json.loads,
        default=None,
        help="JSON {method: lambda} if quality is skipped",
    )
    parser.add_argument(
        "--skip",
        default="",
        help="comma list of sections to skip (quality,noisy,classification,speed)",
    )
    args = parser.parse_args(argv)
    args.out = results_path(args.out, RESULTS, args.quick)
    torch.set_num_threads(args.threads)
    size = args.size or (64 if args.quick else 128)
    cap = args.cap if args.cap is not None else (100 if args.quick else None)
    projections = [7, 12] if args.quick else [7, 12, 36]
    skip = set(filter(None, args.skip.split(",")))
    global METHODS_RUN, SINGLE_LAMBDA, ESTIMATOR, TOL  # noqa: PLW0603 - command-line switches
    ESTIMATOR, TOL = args.estimator, args.tol
    METHODS_RUN = [m for m in ["sirt", "tv", "tnv", "linf_vtv"] if m in args.methods.split(",")]
    results: dict[str, Any] = {
        "size": size,
        "iteration_cap": cap,
        "sigma": 0.05,
        "quick": args.quick,
    }
    lam = {"linf_vtv": 0.3, "tnv": 10.0, "tv": 10.0, "sirt": 1.0, **(args.lambdas or {})}
    if args.grid == "single":
        SINGLE_LAMBDA = dict(lam)
    if "quality" not in skip:
        print(
            "== reconstruction quality (mean correlation over 15 bins, sigma 0.05) ==", flush=True
        )
        results["quality"] = quality(size, projections, cap, 0.05)
        lam.update({m: results["quality"]["7"][m]["best_lambda"] for m in METHODS_RUN})
    if "noisy" not in skip:
        print("== two very noisy bins (sigma 1.5 at 48.7 and 101.6 keV) ==", flush=True)
        results["noisy_bins"] = noisy_bins(size, 12 if args.quick else 36, cap, lam, 1.5)
    if "classification" not in skip:
        print(
            "== classification: calibrate on Table 2, classify Table 3, 7 projections ==",
            flush=True,
        )
        results["classification"] = classification(size, 7, cap, lam, 0.05)
    if "speed" not in skip:
        print(f"== speed: {args.speed_size}^2, 15 bins, 7 projections ==", flush=True)
        results["speed"] = speed(args.speed_size, 7, lam, SPEED_TOL, 3)
    _print_tables(results)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1, default=float))
    print(f"wrote {args.out}")
    return 0


def _pct(value: float | None) -> str:
    return "  n/a" if value is None else f"{value:5.2f} %"


def _print_tables(results: dict[str, Any]) -> None:
    if "quality" in results:
        print("\nmean correlation coefficient (best lambda)   SIRT     TV    TNV  Linf-VTV")
        for n_proj, row in results["quality"].items():
            print(
                f"  {n_proj:>3s} projections                          "
                + "  ".join(
                    f"{row[m]['cc']:.4f}" if m in row else "   -  "
                    for m in ["sirt", "tv", "tnv", "linf_vtv"]
                )
            )
    if "classification" in results:
        print("\nclassification, 7 projections      ours |d rho_e| / |d Zeff| %    paper")
        for m, row in results["classification"].items():
            paper = PAPER_CLASSIFICATION[m]
            print(
                f"  {m:9s}                        {_pct(row['mean_abs_d_rho_pct'])} / {_pct(row['mean_abs_d_z_pct'])}           {paper[0]:4.1f} / {paper[1]:3.1f}"
            )
    if "speed" in results:
        sp = results["speed"]
        print(
            f"\nspeed: Linf-VTV / TNV per iteration {sp['linf_vtv_vs_tnv_per_iteration']:.3f}, "
            f"to convergence {sp['linf_vtv_vs_tnv_to_convergence']:.3f}; end to end Linf-VTV "
            f"warm {sp['end_to_end_warm']['seconds']:.2f} s, cold {sp['end_to_end_cold']['seconds']:.2f} s (target 2 s)"
        )


if __name__ == "__main__":
    raise SystemExit(main())
