"""Shape from projections beside SIRT and TV (+ marching cubes / thresholding), measured in the same run.

Run from the repository root: ``python -m benchmarks.bench_shape3d [--quick]``. Prints three
tables and writes ``benchmarks/results/shape3d.json``.

- Single objects (paper B §5.1): five watertight meshes of ours (star, blob_a, blob_b, ring_a,
  ring_b; attenuation 1 per normalised unit), parallel beam, 30 angles over [0, 180), detector
  N x N (192 full, 64 with --quick) covering (-1, 1) of the normalised domain. Data: exact ray
  casting with 3 x 3 rays per pixel (``raycast.py``), never our projector; relative Gaussian
  noise eta = ||e|| / ||p||. Reported: residual projection error ||p_hat - p|| / ||p|| against
  the noise-free data (p_hat of the meshes by the same supersampled ray casting; of the SIRT/TV
  volumes by the voxel projector), and the mean surface distance (symmetric, in detector
  pixels) to the true mesh, for ours and for marching-cubes isosurfaces (level mu / 2) of SIRT
  (100 iterations) and TV (PDHG with adaptive steps, 200 iterations, lambda = 1.6 sqrt(angles)
  max(eta, 0.005) rms(y) times the factor 3^k minimising the residual, walked from 3^-5 until it
  rises, i.e. tuned on the truth, as in the paper).
- Core-shell (paper B §5.2, Table 2): a rounded-cube core (mu 2.5) in a bipyramid-like shell
  (mu 1), tilt +-72 and +-18 degrees in 3 degree steps, eta 0.05; core and shell volumes of ours
  against SIRT / TV thresholded at the midpoints between the true attenuations.
- Speed: the reconstruction loop on a ~20k-face mesh, 30 angles, 192^2 (both modes): median
  per-iteration forward and backward, wall and process CPU time, extrapolated to 500 iterations.
- Ours also with the "large steps" optimiser (Nicolet et al. 2021) on the eta = 0.4 cases.
Threads: torch on ``--threads`` (default 1: this 2-core machine is shared; oversubscribed torch
threads slow small ops down by large factors).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
import zlib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from algorithms.geometry import Parallel3D, VolumeGrid
from algorithms.operators.projector import make_projector
from algorithms.recon import sirt, tv
from algorithms.shape3d.mesh import MeshPart
from algorithms.shape3d.phantoms import (
    CORE_SHELL_ATTENUATIONS,
    SINGLE_OBJECTS,
    blob_a,
    core_shell,
    normalised_parallel3d,
)
from algorithms.shape3d.raycast import raycast_mesh
from algorithms.shape3d.reconstruct import ShapeOptions, reconstruct_shape
from benchmarks.paths import results_path

RESULTS = Path(__file__).resolve().parent / "results" / "shape3d.json"
TV_GAIN = 1.6
TV_ITERATIONS = 200
# The TV weight walk starts at 3^-5 of the formula's weight: at 192^2, noise 0.4, the star's
# walk from 1 ended near there (the formula was tuned on small grids); the walk goes either way.
TV_LADDER_START = 3.0**-5


def geometry(n: int, angles_deg: np.ndarray) -> Parallel3D:
    return normalised_parallel3d(n, angles_deg, units="px")


def noisy(clean: np.ndarray, eta: float, seed: int) -> np.ndarray:
    if eta == 0:
        return clean.astype(np.float32)
    e = np.random.default_rng(seed).standard_normal(clean.shape)
    return (clean + eta * e * np.linalg.norm(clean) / np.linalg.norm(e)).astype(np.float32)


def project_parts(parts: list[MeshPart], mu: dict[int, float], geo: Parallel3D) -> np.ndarray:
    out = np.zeros(geo.data_shape)
    for p in parts:
        out += raycast_mesh(p.vertices, p.faces, mu[p.inside] - mu.get(p.outside, 0.0), geo, 3)
    return out


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def surface_distance(va, fa, vb, fb, pixel: float, samples: int = 200_000) -> float:  # noqa: ANN001
    """Symmetric mean distance between two surfaces (dense samples, nearest neighbours), in pixels."""
    a = trimesh.Trimesh(va, fa, process=False).sample(samples, seed=1)
    b = trimesh.Trimesh(vb, fb, process=False).sample(samples, seed=2)
    da = cKDTree(b).query(a[: samples // 5])[0].mean()
    db = cKDTree(a).query(b[: samples // 5])[0].mean()
    return float(0.5 * (da + db) / pixel)


def isosurface(volume: np.ndarray, level: float, grid: VolumeGrid) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes in world coordinates (contract §1 frame)."""
    if volume.max() <= level:
        return np.zeros((3, 3)), np.array([[0, 1, 2]])
    verts, faces, _, _ = marching_cubes(volume, level)
    nz, ny, nx = grid.shape
    vz, vy, vx = grid.voxel_size
    world = np.stack(
        [
            (verts[:, 2] - (nx - 1) / 2) * vx,
            -(verts[:, 1] - (ny - 1) / 2) * vy,
            (verts[:, 0] - (nz - 1) / 2) * vz,
        ],
        axis=1,
    )
    return world, faces


def voxel_methods(geo: Parallel3D, y: np.ndarray, clean: np.ndarray, eta: float) -> dict[str, Any]:
    """SIRT and TV (weight minimising the residual to the clean data, bracketed) on the volume grid."""
    op = make_projector(geo)
    yt = torch.as_tensor(y)
    out: dict[str, Any] = {}
    t0 = time.perf_counter()
    x_sirt = sirt(op, yt, iterations=100).image
    out["sirt"] = {"image": x_sirt.numpy(), "seconds": time.perf_counter() - t0}
    rms = float(np.sqrt(np.mean(y.astype(np.float64) ** 2)))
    base = TV_GAIN * np.sqrt(geo.num_angles) * max(eta, 0.005) * rms
    tried: dict[float, tuple[float, np.ndarray, float]] = {}

    def run_tv(factor: float) -> float:
        t0 = time.perf_counter()
        # adaptive step balancing: with the fixed ratio, 200 iterations at 192^3 stalled at a
        # residual of 0.087 (star, noise 0.4); adaptive reached 0.028 in the same 200.
        x = tv(op, yt, lam=base * factor, iterations=TV_ITERATIONS, adaptive=True).image
        tried[factor] = (rel(op.forward(x).numpy(), clean), x.numpy(), time.perf_counter() - t0)
        return tried[factor][0]

    # Walk the ladder 3^k from TV_LADDER_START in the improving direction until the residual rises, so the
    # chosen weight is a bracketed minimum, not the edge of a fixed grid.
    start = TV_LADDER_START
    step = 1.0 / 3.0 if run_tv(start) > run_tv(start / 3.0) else 3.0
    factor = start / 3.0 if step < 1 else start
    while 1e-3 < factor * step < 1e2:
        if run_tv(factor * step) >= tried[factor][0]:
            break
        factor *= step
    best_factor = min(tried, key=lambda f: tried[f][0])
    r, img, secs = tried[best_factor]
    best = (r, img, best_factor, secs)
    out["tv_candidates"] = {f"{f:.4g}": v[0] for f, v in sorted(tried.items())}
    out["tv"] = {"image": best[1], "seconds": best[3], "lambda_factor": best[2]}
    for k in ("sirt", "tv"):
        out[k]["residual"] = rel(op.forward(torch.as_tensor(out[k]["image"])).numpy(), clean)
    return out


def shape_options(quick: bool, optimizer: str, template: str, nested: bool = False) -> ShapeOptions:
    if quick:
        return ShapeOptions(
            template=template,  # type: ignore[arg-type]
            iterations=150 if not nested else 200,
            lr_halve_at=120 if not nested else 160,
            remesh_at=(40, 80, 110),
            target_faces=4000,
            optimizer=optimizer,  # type: ignore[arg-type]
            edge=4.0 if not nested else 1.0,
        )
    return ShapeOptions(template=template, optimizer=optimizer, edge=4.0 if not nested else 1.0)  # type: ignore[arg-type]


def single_objects(
    quick: bool,
    noises: list[float],
    size: int | None = None,
    objects: list[str] | None = None,
    rows: list[dict[str, Any]] | None = None,
    save: Any = None,
    largesteps: bool = True,
    baselines: dict[tuple[str, float], dict[str, Any]] | None = None,
    ours_only: bool = False,
) -> list[dict[str, Any]]:
    """One row per (object, noise); appended to ``rows`` and ``save()`` called after each.
    ``baselines``: SIRT/TV rows of an earlier run on the same (deterministic) data, reused;
    ``ours_only``: no SIRT/TV where no earlier row exists (our columns only)."""
    n = size or (64 if quick else 192)
    geo = geometry(n, np.linspace(0, 180, 30, endpoint=False))
    pixel = 2.0 / n
    rows = [] if rows is None else rows
    for name, (make, tmpl) in SINGLE_OBJECTS.items():
        if objects and name not in objects:
            continue
        obj = make()
        clean = raycast_mesh(obj.vertices, obj.faces, 1.0, geo, supersample=3)
        for eta in noises:
            # crc32, not hash(): str hashes are salted per process, so the noise would differ per run.
            y = noisy(clean, eta, seed=zlib.crc32(name.encode()) % 1000)
            row: dict[str, Any] = {"object": name, "noise": eta, "faces_true": len(obj.faces)}
            earlier = (baselines or {}).get((name, eta))
            if earlier is not None:
                row.update({k: v for k, v in earlier.items() if k.startswith(("sirt_", "tv_"))})
                row["baselines_from"] = earlier["baselines_from"]
            elif not ours_only:
                vox = voxel_methods(geo, y, clean, eta)
                for k in ("sirt", "tv"):
                    v, f = isosurface(vox[k]["image"], 0.5, geo.volume)
                    row[f"{k}_residual"] = vox[k]["residual"]
                    row[f"{k}_surface_px"] = surface_distance(v, f, obj.vertices, obj.faces, pixel)
                    row[f"{k}_seconds"] = vox[k]["seconds"]
                row["tv_lambda_factor"] = vox["tv"]["lambda_factor"]
                row["tv_candidates"] = vox["tv_candidates"]
            optimizers = ["adam", "largesteps"] if largesteps and eta == max(noises) else ["adam"]
            for optname in optimizers:
                t0 = time.perf_counter()
                res = reconstruct_shape(y, geo, shape_options(quick, optname, tmpl))
                secs = time.perf_counter() - t0
                tag = "ours" if optname == "adam" else "ours_largesteps"
                p = res.parts[0]
                row[f"{tag}_residual"] = rel(project_parts(res.parts, res.attenuations, geo), clean)
                row[f"{tag}_surface_px"] = surface_distance(
                    p.vertices, p.faces, obj.vertices, obj.faces, pixel
                )
                row[f"{tag}_mu"] = res.attenuations[1]
                row[f"{tag}_faces"] = len(p.faces)
                row[f"{tag}_broken_final"] = res.broken_pixels
                row[f"{tag}_seconds"] = secs
            if "tv_residual" in row:
                row["ratio_residual_ours_tv"] = row["ours_residual"] / row["tv_residual"]
            rows.append(row)
            print(_fmt_single(row), flush=True)
            if save is not None:
                save()
    return rows


def _fmt_single(r: dict[str, Any]) -> str:
    if "tv_residual" not in r:
        return (
            f"{r['object']:7s} eta {r['noise']:.1f} | residual ours {r['ours_residual']:.4f} | "
            f"surface ours {r['ours_surface_px']:.2f} px | {r['ours_seconds']:.0f} s (no baselines)"
        )
    ls = (
        f" | LS {r['ours_largesteps_residual']:.4f} {r['ours_largesteps_surface_px']:.2f}px"
        if "ours_largesteps_residual" in r
        else ""
    )
    return (
        f"{r['object']:7s} eta {r['noise']:.1f} | residual SIRT {r['sirt_residual']:.4f} TV "
        f"{r['tv_residual']:.4f} ours {r['ours_residual']:.4f} (ours/TV {r['ratio_residual_ours_tv']:.2f})"
        f" | surface SIRT {r['sirt_surface_px']:.2f} TV {r['tv_surface_px']:.2f} ours "
        f"{r['ours_surface_px']:.2f} px | {r['ours_seconds']:.0f} s{ls}"
    )


def threshold_volumes(image: np.ndarray, voxel: float) -> dict[int, float]:
    mu1, mu2 = CORE_SHELL_ATTENUATIONS[1], CORE_SHELL_ATTENUATIONS[2]
    outer = image > 0.5 * mu1
    core = image > 0.5 * (mu1 + mu2)
    return {1: float((outer & ~core).sum() * voxel), 2: float(core.sum() * voxel)}


def core_shell_case(
    quick: bool, tilts: tuple[int, ...] = (72, 18), stretch: float = 1.0
) -> list[dict[str, Any]]:
    """``stretch`` scales the phantom along y (the beam at 0 degrees): a particle that is not
    isotropic in the rotation plane, against which the "isotropic" attenuation rule is biased."""
    n = 64 if quick else 128
    parts = [replace(p, vertices=p.vertices * np.array([1.0, stretch, 1.0])) for p in core_shell()]
    truth = {1: parts[0].volume - parts[1].volume, 2: parts[1].volume}
    rows = []
    for tilt in tilts:
        geo = geometry(n, np.arange(-tilt, tilt + 0.1, 3.0))
        clean = project_parts(parts, {0: 0.0, **CORE_SHELL_ATTENUATIONS}, geo)
        y = noisy(clean, 0.05, seed=tilt)
        vox = voxel_methods(geo, y, clean, 0.05)
        voxel = float(np.prod(geo.volume.voxel_size))
        row: dict[str, Any] = {
            "tilt": tilt,
            "angles": geo.num_angles,
            "stretch_y": stretch,
            "truth": truth,
        }
        for k in ("sirt", "tv"):
            row[k] = threshold_volumes(vox[k]["image"], voxel)
        known = (CORE_SHELL_ATTENUATIONS[1], CORE_SHELL_ATTENUATIONS[2])
        # tag: (optimizer, attenuations known and held fixed, attenuation rule when fitted);
        # the "isotropic" rule acts below 90 degrees of range only, so "_joint" at +-18 only.
        variants: dict[str, tuple[str, bool, str]] = {
            "ours": ("adam", False, "isotropic"),
            "ours_largesteps": ("largesteps", False, "isotropic"),
            "ours_known": ("adam", True, "isotropic"),
            "ours_largesteps_known": ("largesteps", True, "isotropic"),
        }
        if tilt < 45:
            variants["ours_joint"] = ("adam", False, "joint")
        for tag, (optname, is_known, rule) in variants.items():
            t0 = time.perf_counter()
            opts = shape_options(quick, optname, "nested", nested=True)
            opts = replace(opts, attenuation_estimate=rule)  # type: ignore[arg-type]
            if is_known:
                opts = replace(opts, attenuations=known, fit_attenuations=False)
            res = reconstruct_shape(y, geo, opts)
            row[tag] = res.volumes()
            row[f"{tag}_mu"] = res.attenuations
            row[f"{tag}_seconds"] = time.perf_counter() - t0
            checks = [e for e in res.events if e["event"] == "nesting_check"]
            row[f"{tag}_nesting_ok"] = bool(checks and checks[-1]["ok"])
        methods = ("sirt", "tv", *variants)
        for k in methods:
            row[f"{k}_error"] = {lab: abs(row[k][lab] - truth[lab]) / truth[lab] for lab in (1, 2)}
            row[f"{k}_signed_error"] = {
                lab: (row[k][lab] - truth[lab]) / truth[lab] for lab in (1, 2)
            }
        rows.append(row)
        print(
            f"core-shell +-{tilt}: truth core {truth[2]:.4f} shell {truth[1]:.4f} | "
            + " | ".join(
                f"{k} core {row[k][2]:.4f} ({100 * row[k + '_signed_error'][2]:+.1f}%) shell "
                f"{row[k][1]:.4f} ({100 * row[k + '_signed_error'][1]:+.1f}%)"
                for k in methods
            ),
            flush=True,
        )
    return rows


def speed(iterations: int) -> dict[str, Any]:
    """Per-iteration forward/backward of the fit loop at ~20k faces, 30 angles, 192^2."""
    n = 192
    geo = geometry(n, np.linspace(0, 180, 30, endpoint=False))
    obj = blob_a(5)  # 20480 faces
    y = raycast_mesh(obj.vertices, obj.faces, 1.0, geo, supersample=1).astype(np.float32)
    start = MeshPart(obj.vertices * 0.97, obj.faces, inside=1)
    opt = ShapeOptions(
        iterations=iterations, remesh_at=(), estimate_attenuation=False, attenuations=(1.0,)
    )
    c0 = time.process_time()
    t0 = time.perf_counter()
    res = reconstruct_shape(y, geo, opt, initial_parts=[start])
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    recs = res.convergence[1:]  # the first iteration carries one-off costs
    fwd = statistics.median(r["seconds_forward"] for r in recs)
    bwd = statistics.median(r["seconds_backward"] for r in recs)
    per_iter = statistics.median(r["seconds_iteration"] for r in recs)
    return {
        "faces": len(obj.faces),
        "angles": 30,
        "detector": [n, n],
        "iterations_timed": iterations,
        "forward_s_median": fwd,
        "backward_s_median": bwd,
        "wall_s_per_iteration": per_iter,
        "cpu_s_per_iteration": cpu / iterations,
        "wall_s_total_including_first": wall,
        "extrapolated_500_iterations_s": 500 * per_iter,
        "extrapolated_500_iterations_cpu_s": 500 * cpu / iterations,
        "threads": torch.get_num_threads(),
    }


def _earlier_baselines(paths: list[Path], size: int) -> dict[tuple[str, float], dict[str, Any]]:
    """SIRT/TV rows by (object, noise) from earlier results files (the data are deterministic:
    ray casting and crc32-seeded noise), a later file's fields winning; rows need the same size."""
    found: dict[tuple[str, float], dict[str, Any]] = {}
    for path in paths:
        doc = json.loads(path.read_text())
        if doc.get("single_size", size) != size:
            raise SystemExit(f"{path}: single_size {doc.get('single_size')} != {size}")
        for row in doc.get("single", doc.get("rows", [])):
            if "tv_residual" in row:
                key = (row["object"], float(row["noise"]))
                names = [n for n in (found.get(key, {}).get("baselines_from"), path.name) if n]
                found[key] = {**found.get(key, {}), **row, "baselines_from": " + ".join(names)}
    return found


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="64^2, fewer iterations and noise levels")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip", nargs="*", default=[], choices=["single", "coreshell", "speed"])
    ap.add_argument("--noise", nargs="*", type=float, help="noise levels of the single objects")
    ap.add_argument(
        "--size",
        type=int,
        help="detector N x N and volume N^3 of the single objects (192; 64 quick)",
    )
    ap.add_argument("--objects", nargs="*", help="subset of the single objects")
    ap.add_argument(
        "--no-largesteps",
        action="store_true",
        help="single objects: skip the large-steps fit (otherwise run at the highest noise level)",
    )
    ap.add_argument(
        "--baselines-from",
        type=Path,
        nargs="*",
        default=[],
        help="single objects: reuse SIRT/TV rows of earlier results files (same size, object, noise)",
    )
    ap.add_argument(
        "--ours-only",
        action="store_true",
        help="single objects: skip SIRT/TV where --baselines-from has no row (our columns only)",
    )
    ap.add_argument("--tilts", nargs="*", type=int, default=[72, 18], help="core-shell tilt ranges")
    ap.add_argument(
        "--stretch", type=float, default=1.0, help="core-shell phantom scaled along y (anisotropy)"
    )
    ap.add_argument("--out", type=Path, default=RESULTS, help="results file")
    args = ap.parse_args(argv)
    args.out = results_path(args.out, RESULTS, args.quick)
    torch.set_num_threads(args.threads)
    results: dict[str, Any] = {
        "quick": args.quick,
        "machine": platform.processor() or platform.machine(),
        "threads": args.threads,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)

    def save() -> None:  # after each row, so that a cut run keeps what it measured
        args.out.write_text(json.dumps(results, indent=1, default=float))

    if "speed" not in args.skip:
        results["speed"] = speed(10 if args.quick else 30)
        s = results["speed"]
        print(
            f"speed ({s['faces']} faces, 30 angles, 192^2, {s['threads']} thread): forward "
            f"{s['forward_s_median']:.3f} s, backward {s['backward_s_median']:.3f} s, "
            f"{s['wall_s_per_iteration']:.3f} s/iteration wall ({s['cpu_s_per_iteration']:.3f} s CPU) -> "
            f"500 iterations {s['extrapolated_500_iterations_s']:.0f} s (paper: 720-817 s, Titan X)",
            flush=True,
        )
    if "single" not in args.skip:
        noises = args.noise or ([0.4] if args.quick else [0.0, 0.1, 0.2, 0.3, 0.4])
        results["single_size"] = args.size or (64 if args.quick else 192)
        results["single"] = []
        baselines = _earlier_baselines(args.baselines_from, results["single_size"])
        single_objects(
            args.quick,
            noises,
            args.size,
            args.objects,
            results["single"],
            save,
            not args.no_largesteps,
            baselines,
            args.ours_only,
        )
    if "coreshell" not in args.skip:
        results["core_shell"] = core_shell_case(args.quick, tuple(args.tilts), args.stretch)
    save()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
