"""Pipeline of the classic reconstructions (fbp, sirt, sart, cgls, tv): load, reconstruct, write volume.h5."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from algorithms.geometry import Geometry, Parallel3D
from algorithms.io.datasets import Dataset, DatasetError, load_dataset
from algorithms.io.outputs import write_convergence, write_volume
from algorithms.progress import Callback
from algorithms.recon.result import ReconResult
from workers.catalog import catalog
from workers.params.classic import (
    CGLSParams,
    FBPParams,
    SARTParams,
    SIRTParams,
    TVParams,
)
from workers.pipelines.context import JobContext

ClassicParams = FBPParams | SIRTParams | SARTParams | CGLSParams | TVParams
_NAMES: dict[type, str] = {
    FBPParams: "fbp",
    SIRTParams: "sirt",
    SARTParams: "sart",
    CGLSParams: "cgls",
    TVParams: "tv",
}
# Share of the job's progress bar: loading first, writing last.
_LOAD, _WRITE = 0.05, 0.95


def auto_tv_lambda(op: Any, y: torch.Tensor, relative: float) -> float:
    """A scale-free TV weight: ``relative`` times the mean of |A^T y| over the image.

    The data term's gradient at x = 0 is -A^T y, so this weight keeps the TV term's pull
    comparable to the data's whatever the attenuation units, pixel size or number of angles.
    """
    back = op.adjoint(y.to(device=op.device, dtype=torch.float32))
    return float(relative * back.abs().mean())


def _voxel_scale(geometry: Geometry) -> float:
    """The geometric-mean voxel size, the length scale TV's step sizes need (recon/tv.py)."""
    sizes = [float(v) for v in geometry.volume.voxel_size]
    return float(math.prod(sizes) ** (1.0 / len(sizes)))


def _iterative(
    name: str,
    params: ClassicParams,
    op: Any,
    y: torch.Tensor,
    callback: Callback,
    length_scale: float = 1.0,
) -> tuple[ReconResult, dict[str, Any]]:
    """Run one iterative algorithm on one operator; returns the result and the settings used."""
    from algorithms.recon.cgls import cgls
    from algorithms.recon.sart import sart
    from algorithms.recon.sirt import sirt
    from algorithms.recon.tv import tv

    if isinstance(params, SIRTParams):
        res = sirt(
            op,
            y,
            iterations=params.iterations,
            relaxation=params.relaxation,
            nonneg=params.nonneg,
            callback=callback,
        )
        return res, {}
    if isinstance(params, SARTParams):
        res = sart(
            op,
            y,
            iterations=params.iterations,
            subsets=params.subsets,
            relaxation=params.relaxation,
            order=params.order,
            seed=params.seed,
            nonneg=params.nonneg,
            callback=callback,
        )
        return res, {"subsets_used": params.subsets or int(op.range_shape[0])}
    if isinstance(params, CGLSParams):
        return cgls(op, y, iterations=params.iterations, tol=params.tol, callback=callback), {}
    if isinstance(params, TVParams):
        lam = (
            params.lam if params.lam is not None else auto_tv_lambda(op, y, params.lambda_relative)
        )
        res = tv(
            op,
            y,
            lam,
            iterations=params.iterations,
            nonneg=params.nonneg,
            tol=params.tol,
            length_scale=length_scale,
            callback=callback,
        )
        return res, {"lambda_used": lam}
    raise ValueError(f"{name} is not an iterative algorithm")


def _combine_records(per_slice: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Slice-wise records merged per iteration: residuals add in quadrature (the 3D residual)."""
    longest = max((len(r) for r in per_slice), default=0)
    merged: list[dict[str, Any]] = []
    for i in range(longest):
        rows = [r[min(i, len(r) - 1)] for r in per_slice if r]
        out: dict[str, Any] = {"iteration": i + 1}
        for key in ("residual", "objective"):
            vals = [row.get(key) for row in rows]
            nums = [float(v) for v in vals if isinstance(v, int | float)]
            if nums and len(nums) == len(vals):
                total = math.sqrt(sum(v * v for v in nums)) if key == "residual" else sum(nums)
                out[key] = total
        merged.append(out)
    return merged


def reconstruct(
    name: str,
    params: ClassicParams,
    geometry: Geometry,
    data: np.ndarray,
    callback_for: Callable[[str, float, float], Callback],
) -> tuple[torch.Tensor, list[dict[str, Any]], dict[str, Any]]:
    """Reconstruct ``data`` (float32, the geometry's layout); parallel3d with one volume slice per
    detector row runs slice by slice, any other parallel3d volume with the 3D operator.

    ``callback_for(stage, lo, hi)`` gives the algorithm callback for the progress share [lo, hi].
    Returns the volume, the convergence records and extra settings used (e.g. ``lambda_used``).
    """
    from algorithms.operators.projector import make_projector
    from algorithms.recon.fbp import fbp

    device = params.device
    if isinstance(params, FBPParams):
        vol = fbp(geometry, data, filter=params.filter, device=device)
        return vol, [], {}
    if isinstance(geometry, Parallel3D) and geometry.one_slice_per_row:
        # slice-separable: the same 2D problem per detector row, so slabs give identical slices
        slice_geo = geometry.slice_geometry()
        op = make_projector(slice_geo, device=device)
        rows = data.shape[1]
        slices, records, extras = [], [], []
        for r in range(rows):
            lo = _LOAD + (_WRITE - _LOAD) * r / rows
            hi = _LOAD + (_WRITE - _LOAD) * (r + 1) / rows
            y = torch.as_tensor(np.ascontiguousarray(data[:, r, :]), device=op.device)
            res, extra = _iterative(
                name,
                params,
                op,
                y,
                callback_for(f"{name} slice {r + 1}/{rows}", lo, hi),
                _voxel_scale(slice_geo),
            )
            slices.append(res.image)
            records.append(res.convergence)
            extras.append(extra)
        summary: dict[str, Any] = {}
        if extras and "lambda_used" in extras[0]:
            summary["lambda_used"] = [e["lambda_used"] for e in extras]
        return torch.stack(slices), _combine_records(records), summary
    op = make_projector(geometry, device=device)
    y = torch.as_tensor(np.ascontiguousarray(data), device=op.device)
    res, extra = _iterative(
        name, params, op, y, callback_for(name, _LOAD, _WRITE), _voxel_scale(geometry)
    )
    return res.image, res.convergence, extra


def _relative_residual(
    geometry: Geometry, volume: torch.Tensor, data: np.ndarray, device: str
) -> float:
    from algorithms.operators.projector import make_projector

    op = make_projector(geometry, device=device)
    y = torch.as_tensor(data, device=op.device)
    r = op.forward(volume.to(op.device)) - y
    return float(torch.linalg.vector_norm(r) / max(float(torch.linalg.vector_norm(y)), 1e-30))


def run(ctx: JobContext, params: ClassicParams) -> dict[str, Any]:
    """Load ``ctx.dataset_path`` (``ctx.geometry`` overriding, ``ctx.rows`` slab), reconstruct,
    write ``volume.h5`` and ``convergence.json`` under ``ctx.outdir``; return a JSON-safe summary.
    """
    name = _NAMES[type(params)]
    entry = catalog()[name]
    start = time.perf_counter()
    ctx.progress(stage="load", fraction=0.0, message=ctx.dataset_path.name)  # no server paths
    center = ctx.extra.get("center_offset")
    ds: Dataset = load_dataset(
        ctx.dataset_path,
        geometry=ctx.geometry,
        rows=ctx.rows,
        center_offset=float(center) if center is not None else None,
    )
    if ds.kind != "projections":
        raise ValueError(f"{name} reconstructs single-channel projections, got {ds.kind} data")
    if isinstance(params, SARTParams) and (params.subsets or 0) > ds.geometry.num_angles:
        raise DatasetError(
            f"sart: subsets={params.subsets} exceeds the dataset's {ds.geometry.num_angles} angles"
        )
    # the data are in; what follows until the first iteration is the algorithm's own setup
    # (projector plans, step sizes by power iteration: seconds on a 3D grid), not loading
    ctx.progress(
        stage="setup", fraction=_LOAD, message=f"data {list(ds.data.shape)}; preparing {name}"
    )
    volume, records, extra = reconstruct(name, params, ds.geometry, ds.data, ctx.callback)
    # FBP builds no projector; one just for the residual would cost more than the FBP itself
    residual = (
        None
        if isinstance(params, FBPParams)
        else _relative_residual(ds.geometry, volume, ds.data, params.device)
    )
    seconds = time.perf_counter() - start
    ctx.progress(stage="write", fraction=_WRITE, message="volume.h5")
    params_json = params.model_dump(mode="json", by_alias=True)
    vol_np = volume.detach().cpu().numpy().astype(np.float32)
    write_volume(
        ctx.artifact("volume.h5"),
        vol_np,
        ds.geometry_json,
        algorithm=name,
        algorithm_version=entry.version,
        params=params_json,
        extra_attrs={
            "center_offset_used": ds.meta["center_offset_used"],
            "rows": ds.meta["rows"],
            **extra,
        },
    )
    summary: dict[str, Any] = {
        "algorithm": name,
        "algorithm_version": entry.version,
        "shape": list(vol_np.shape),
        "center_offset_used": ds.meta["center_offset_used"],
        "center_offset_estimated": ds.meta["center_offset_estimated"],
        "center_offset_method": ds.meta.get("center_offset_method"),
        "rows": ds.meta["rows"],
        "iterations": len(records),
        "final_relative_residual": residual,
        "seconds": round(seconds, 3),
        **extra,
        "warnings": list(ds.meta.get("warnings", [])),
    }
    write_convergence(ctx.artifact("convergence.json"), records, **summary)
    ctx.progress(stage="done", fraction=1.0, message="")
    return summary
