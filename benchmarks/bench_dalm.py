"""DALM benchmark: paper A Table I (PSNR/SSIM vs noise), limited angle Dice, fan beam, Table II timing.

Baselines measured in the same run on the same data: SART (5 random-order sweeps), TV (100 PDHG
iterations, scale-free weight) and TV followed by k-means into the phantom's materials. Data are exact
analytic line integrals of the foundation's five material phantoms (no inverse crime: DALM's
mesh cannot represent the disks and ellipses exactly), 30 angles over 180 degrees, 256 detector
pixels; the truth is the phantom rasterised on the 256^2 grid (4x4 supersampled, i.e. a
downscaled finer image). Run: ``python -m benchmarks.bench_dalm [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from algorithms.dalm import DALMParams, dalm
from algorithms.dalm.init import kmeans_1d
from algorithms.geometry import Fan2D, Parallel2D, VolumeGrid
from algorithms.metrics import dice, psnr, ssim
from algorithms.operators.projector import make_projector
from algorithms.phantoms.materials import material_phantoms
from algorithms.recon.sart import sart
from algorithms.recon.tv import tv
from algorithms.simulate import default_geometry, simulate_dataset
from benchmarks.paths import results_path

RESULTS = Path(__file__).parent / "results" / "dalm.json"
PAPER_TABLE_I = {  # eta: (SART psnr, TVR-DART psnr, DALM psnr, SART ssim, TVR-DART ssim, DALM ssim)
    0.00: (24.5, 24.2, 24.8, 0.88, 0.96, 0.97),
    0.01: (23.8, 22.7, 24.7, 0.84, 0.93, 0.97),
    0.02: (22.4, 19.4, 24.1, 0.76, 0.82, 0.96),
    0.03: (20.8, 19.0, 23.1, 0.70, 0.81, 0.90),
}
TV_RELATIVE = 0.01  # TV weight relative to mean |A^T y| (the classic pipeline's default)
SART_SWEEPS = 5
INIT = ["auto"]  # DALM's init (--init)
NOISE_SEED = [0]  # seed of the simulated noise (--seed)
SAMPLING = ["edge"]  # residual sampling of eq. 7 (--sampling)
TV_ITERATIONS = 100


def parallel(n: int, angles: int = 30, lo_deg: float = 0.0, hi_deg: float = 180.0) -> Parallel2D:
    theta = np.deg2rad(np.linspace(lo_deg, hi_deg, angles, endpoint=False))
    return Parallel2D(
        angles=tuple(theta), det_count=n, volume=VolumeGrid(shape=(n, n), voxel_size=(1.0, 1.0))
    )


def _save_partial(obj: dict) -> None:
    """Results so far (a long run that is cut short still leaves its rows)."""
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.with_name("dalm.partial.json").write_text(json.dumps(obj, indent=1))


def run_baselines(
    geometry: Any, data: np.ndarray, materials: int
) -> dict[str, tuple[np.ndarray, float]]:
    """SART, TV and TV + k-means images with their times (seconds)."""
    op = make_projector(geometry)
    y = torch.as_tensor(data, dtype=torch.float32)
    out: dict[str, tuple[np.ndarray, float]] = {}
    t0 = time.perf_counter()
    img = sart(op, y, iterations=SART_SWEEPS, order="random", seed=0).image.numpy()
    out["SART"] = (img, time.perf_counter() - t0)
    t0 = time.perf_counter()
    lam = TV_RELATIVE * float(op.adjoint(y).abs().mean())
    img_tv = tv(op, y, lam, iterations=TV_ITERATIONS).image.numpy()
    t_tv = time.perf_counter() - t0
    out["TV"] = (img_tv, t_tv)
    t0 = time.perf_counter()
    flat = img_tv.ravel().astype(np.float64)
    labels, centres = kmeans_1d(flat, materials, fixed_zero=True)
    out["TV+kmeans"] = (
        centres[labels].reshape(img_tv.shape).astype(np.float32),
        t_tv + time.perf_counter() - t0,
    )
    return out


def segment(image: np.ndarray, materials: int) -> np.ndarray:
    """Labels of an image by k-means into ``materials`` (background pinned at 0)."""
    labels, _ = kmeans_1d(image.ravel().astype(np.float64), materials, fixed_zero=True)
    return labels.reshape(image.shape)


def mesh_sizes(alm: Any) -> dict[str, int]:
    edges = {
        tuple(sorted(e))
        for t in alm.triangles.tolist()
        for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
    }
    return {
        "vertices": len(alm.vertices),
        "edges": len(edges),
        "faces": len(alm.triangles),
        "interface_vertices": int(alm.interface_vertices().sum()),
    }


def table_i(n: int, phantoms: list[str], etas: list[float]) -> list[dict]:
    rows = []
    lib = material_phantoms()
    geometry = parallel(n)
    for name in phantoms:
        for eta in etas:
            sim = simulate_dataset(lib[name], geometry, noise=eta, seed=NOISE_SEED[0])
            assert sim.data is not None and sim.attenuations is not None and sim.labels is not None
            materials = len(sim.attenuations)
            truth = sim.volume
            base = run_baselines(geometry, sim.data, materials)
            t0 = time.perf_counter()
            res = dalm(
                sim.data,
                geometry,
                DALMParams(materials=materials, init=INIT[0], sampling=SAMPLING[0]),
            )
            t_dalm = time.perf_counter() - t0
            row: dict[str, Any] = {"phantom": name, "eta": eta, "materials": materials}
            images = {k: v[0] for k, v in base.items()}
            images["DALM"] = res.alm.image((n, n))
            times = {k: v[1] for k, v in base.items()}
            times["DALM"] = t_dalm
            for method, img in images.items():
                row[method] = {
                    "psnr": psnr(img, truth),
                    "ssim": ssim(img, truth),
                    "seconds": times[method],
                }
            row["DALM"]["iterations"] = len(res.convergence)
            row["DALM"]["timings"] = res.timings
            row["DALM"]["mesh"] = mesh_sizes(res.alm)
            row["DALM"]["starts"] = res.starts
            rel = np.abs(res.alm.attenuations[1:] - sim.attenuations[1:]) / sim.attenuations[1:]
            row["DALM"]["attenuation_error_max"] = float(rel.max())
            rows.append(row)
            _save_partial({"table_i": rows})
            print(
                f"  {name:16s} eta={eta:.2f}  "
                + "  ".join(f"{m} {row[m]['psnr']:.1f}/{row[m]['ssim']:.3f}" for m in images)
                + f"  DALM {t_dalm:.1f}s ({len(res.convergence)} it)",
                flush=True,
            )
    return rows


def limited_angle(n: int, name: str, ranges: list[float]) -> list[dict]:
    rows = []
    phantom = material_phantoms()[name]
    for half in ranges:
        geometry = parallel(n, 30, -half, half)
        sim = simulate_dataset(phantom, geometry, noise=0.0, seed=0)
        assert sim.data is not None and sim.attenuations is not None and sim.labels is not None
        materials = len(sim.attenuations)
        base = run_baselines(geometry, sim.data, materials)
        res = dalm(
            sim.data, geometry, DALMParams(materials=materials, init=INIT[0], sampling=SAMPLING[0])
        )
        seg = {"SART": segment(base["SART"][0], materials), "TV": segment(base["TV"][0], materials)}
        seg["DALM"] = res.alm.rasterize((n, n))
        row: dict[str, Any] = {"phantom": name, "range_deg": [-half, half]}
        for method, labels in seg.items():
            row[method] = {str(k): dice(labels, sim.labels, k) for k in range(1, materials)}
        row["DALM_starts"] = res.starts
        rows.append(row)
        print(
            f"  {name} [-{half:.0f}, {half:.0f}] deg  "
            + "  ".join(f"{m} Dice min {min(row[m].values()):.3f}" for m in seg),
            flush=True,
        )
    return rows


def fan_beam(n: int, phantoms: list[str], eta: float) -> list[dict]:
    rows = []
    lib = material_phantoms()
    geometry = default_geometry("fan2d", size=n, angles=30, arc_deg=360.0)
    assert isinstance(geometry, Fan2D)
    for name in phantoms:
        sim = simulate_dataset(lib[name], geometry, noise=eta, seed=NOISE_SEED[0])
        assert sim.data is not None and sim.attenuations is not None and sim.labels is not None
        materials = len(sim.attenuations)
        base = run_baselines(geometry, sim.data, materials)
        res = dalm(
            sim.data, geometry, DALMParams(materials=materials, init=INIT[0], sampling=SAMPLING[0])
        )
        images = {k: v[0] for k, v in base.items()}
        images["DALM"] = res.alm.image((n, n))
        row: dict[str, Any] = {"phantom": name, "eta": eta}
        for method, img in images.items():
            row[method] = {"psnr": psnr(img, sim.volume), "ssim": ssim(img, sim.volume)}
        row["DALM"]["starts"] = res.starts
        rows.append(row)
        print(
            f"  fan {name:16s} eta={eta:.2f}  "
            + "  ".join(f"{m} {row[m]['psnr']:.1f}/{row[m]['ssim']:.3f}" for m in images),
            flush=True,
        )
    return rows


def summarise(rows: list[dict], etas: list[float]) -> list[dict]:
    out = []
    methods = ("SART", "TV", "TV+kmeans", "DALM")
    for eta in etas:
        sel = [r for r in rows if r["eta"] == eta]
        entry: dict[str, Any] = {"eta": eta}
        for m in methods:
            entry[m] = {
                "psnr": statistics.mean(r[m]["psnr"] for r in sel),
                "ssim": statistics.mean(r[m]["ssim"] for r in sel),
                "seconds_median": statistics.median(r[m]["seconds"] for r in sel),
            }
        entry["dalm_time_ratio_to_sart"] = statistics.median(
            r["DALM"]["seconds"] / r["SART"]["seconds"] for r in sel
        )
        out.append(entry)
    return out


def report(summary: list[dict], rows: list[dict]) -> None:
    """Print the summary table beside paper A's Table I and the Table II-style timing split."""
    methods = ("SART", "TV", "TV+kmeans", "DALM")
    print(
        "mean over phantoms  PSNR (dB): SART TV TV+km DALM | SSIM: SART TV TV+km DALM | paper (SART/TVR-DART/DALM)"
    )
    for s in summary:
        paper = PAPER_TABLE_I.get(s["eta"])
        ptxt = (
            f"{paper[0]:.1f}/{paper[1]:.1f}/{paper[2]:.1f} dB, {paper[3]:.2f}/{paper[4]:.2f}/{paper[5]:.2f}"
            if paper
            else ""
        )
        print(
            f"eta {s['eta']:.2f}  "
            + " ".join(f"{s[m]['psnr']:6.2f}" for m in methods)
            + " | "
            + " ".join(f"{s[m]['ssim']:6.3f}" for m in methods)
            + f" | {ptxt}"
        )
    for s in summary:
        print(
            f"time per phantom, eta {s['eta']:.2f} (median s): SART {s['SART']['seconds_median']:.1f}, "
            f"TV {s['TV']['seconds_median']:.1f}, DALM {s['DALM']['seconds_median']:.1f} "
            f"(DALM / SART x{s['dalm_time_ratio_to_sart']:.2f})"
        )
    for r in sorted(rows, key=lambda row: row["eta"]):
        if r["phantom"] == "foam":
            t, mesh = r["DALM"]["timings"], r["DALM"]["mesh"]
            print(
                f"Table II (foam, eta {r['eta']:.2f}, l1 = 4): initialisation {t['initialisation']:.1f} s, projection and "
                f"estimates {t['projection_and_estimates']:.1f} s, deformation {t['deformation']:.1f} s, "
                f"total {t['total']:.1f} s ({r['DALM']['iterations']} iterations); mesh {mesh}"
            )
            break


def merge(paths: list[Path], out: Path) -> None:
    """Concatenate the rows of several runs (phantoms split over processes) and re-summarise."""
    parts = [json.loads(p.read_text()) for p in paths]
    rows = [r for part in parts for r in part["table_i"]]
    summary = summarise(rows, sorted({r["eta"] for r in rows}))
    merged = dict(parts[0])
    merged.update(
        table_i=rows,
        summary=summary,
        limited_angle=[r for part in parts for r in part["limited_angle"]],
        fan_beam=[r for part in parts for r in part["fan_beam"]],
        seconds=sum(part["seconds"] for part in parts),
    )
    report(summary, rows)
    out.write_text(json.dumps(merged, indent=1))
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--quick", action="store_true", help="128^2, two phantoms, two noise levels"
    )
    parser.add_argument("--phantoms", default=None, help="comma-separated subset of the phantoms")
    parser.add_argument("--no-extra", action="store_true", help="skip limited angle and fan beam")
    parser.add_argument("--only-extra", action="store_true", help="skip Table I")
    parser.add_argument(
        "--limited-phantoms",
        default="three_materials",
        help="comma-separated phantoms of the limited-angle part (the paper uses its Phantom 2)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help="result file")
    parser.add_argument("--size", type=int, default=None, help="grid size (default 256, quick 128)")
    parser.add_argument("--etas", default=None, help="comma-separated noise levels")
    parser.add_argument("--init", default="auto", help="DALM init (auto, tv_image, tv, fbp)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated noise")
    parser.add_argument(
        "--sampling", default="edge", choices=["edge", "vertex"], help="residual sampling, eq. 7"
    )
    parser.add_argument("--merge", nargs="+", type=Path, help="merge these result files into --out")
    args = parser.parse_args()
    args.out = results_path(args.out, RESULTS, args.quick)
    if args.merge:
        merge(args.merge, args.out)
        return
    torch.set_num_threads(2)
    INIT[0] = args.init
    NOISE_SEED[0] = args.seed
    SAMPLING[0] = args.sampling
    if args.quick:
        n, phantoms, etas = 128, ["two_materials", "three_materials"], [0.0, 0.03]
        ranges, fan_names = [60.0], ["two_materials"]
    else:
        n, phantoms, etas = 256, list(material_phantoms()), [0.0, 0.01, 0.02, 0.03]
        ranges, fan_names = [60.0, 45.0], ["two_materials", "three_materials"]
    if args.phantoms:
        phantoms = args.phantoms.split(",")
    if args.size:
        n = args.size
    if args.etas:
        etas = [float(e) for e in args.etas.split(",")]
    if args.no_extra:
        ranges, fan_names = [], []
    if args.only_extra:
        phantoms, etas = [], []
    started = time.perf_counter()
    print(f"Table I ({n}^2, 30 angles over 180 deg, PSNR/SSIM):", flush=True)
    rows = table_i(n, phantoms, etas)
    summary = summarise(rows, etas)
    print("Limited angle (30 angles, noise-free):", flush=True)
    limited = [
        row for name in args.limited_phantoms.split(",") for row in limited_angle(n, name, ranges)
    ]
    print("Fan beam (30 angles over 360 deg, eta = 0.01):", flush=True)
    fan = fan_beam(n, fan_names, 0.01)
    print()
    report(summary, rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "size": n,
                "angles": 30,
                "quick": args.quick,
                "init": args.init,
                "seed": args.seed,
                "sampling": args.sampling,
                "table_i": rows,
                "summary": summary,
                "limited_angle": limited,
                "fan_beam": fan,
                "paper_table_i": {str(k): v for k, v in PAPER_TABLE_I.items()},
                "seconds": time.perf_counter() - started,
            },
            indent=1,
        )
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
