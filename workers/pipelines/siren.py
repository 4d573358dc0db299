"""Pipeline of the SIREN reconstruction: load, fit the network, write volume, weights and convergence."""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from algorithms.inr.fit import PRESETS, FitSettings, fit_siren
from algorithms.inr.network import SirenConfig
from algorithms.inr.weights import save_function
from algorithms.io.datasets import load_dataset
from algorithms.io.outputs import write_convergence, write_json, write_volume
from workers.catalog import catalog
from workers.params.siren import SirenParams
from workers.pipelines.context import JobContext, atomic_path

WEIGHTS, CONFIG = "siren_weights.safetensors", "siren_config.json"
_LOAD, _FIT = 0.05, 0.9  # progress shares: loading, then fitting, then sampling and writing
_OPTIONAL = (
    "iterations",
    "lam",
    "batch_size",
    "samples",
    "learning_rate",
    "stratified",
    "lr_schedule",
    "compile",
    "regulariser_lines",
    "regulariser_power",
)


def resolve_settings(params: SirenParams) -> tuple[str, FitSettings]:
    """The preset (default: fast on the CPU, paper on CUDA) with the fields the user set."""
    preset = params.preset or ("paper" if params.device == "cuda" else "fast")
    overrides: dict[str, Any] = {
        name: getattr(params, name) for name in _OPTIONAL if getattr(params, name) is not None
    }
    return preset, replace(PRESETS[preset], seed=params.seed, **overrides)


def _public_names(settings: dict[str, Any]) -> dict[str, Any]:
    return {("lambda" if key == "lam" else key): value for key, value in settings.items()}


def run(ctx: JobContext, params: SirenParams) -> dict[str, Any]:
    """Fit the SIREN to ``ctx.dataset_path`` (``ctx.geometry`` overriding) and write ``volume.h5``
    (sampled ``upsample`` times finer), the weights (safetensors + JSON config) and
    ``convergence.json`` under ``ctx.outdir``; return a JSON-safe summary."""
    entry = catalog()["siren"]
    start = time.perf_counter()
    ctx.progress(stage="load", fraction=0.0, message=ctx.dataset_path.name)  # no server paths
    center = ctx.extra.get("center_offset")
    ds = load_dataset(
        ctx.dataset_path,
        geometry=ctx.geometry,
        rows=ctx.rows,
        center_offset=float(center) if center is not None else None,
    )
    if ds.kind != "projections":
        raise ValueError(f"siren reconstructs single-channel projections, got {ds.kind} data")
    ctx.progress(stage="load", fraction=_LOAD, message=f"data {list(ds.data.shape)}")
    preset, settings = resolve_settings(params)
    network = SirenConfig(
        in_features=ds.geometry.volume.ndim,
        width=params.width,
        depth=params.depth,
        omega=params.omega,
    )
    if settings.compile:  # the first step compiles (tens of seconds): say so, not "load"
        ctx.progress(stage="siren", fraction=_LOAD, message="compiling the network step")
    result = fit_siren(
        ds.geometry,
        np.asarray(ds.data, dtype=np.float32),
        network=network,
        settings=settings,
        callback=ctx.callback("siren", _LOAD, _FIT),
        device=params.device,
    )
    ctx.progress(stage="sample", fraction=_FIT, message=f"upsample {params.upsample}")
    function = result.function
    volume = function.sample(upsample=params.upsample, supersample=params.supersample)
    grid = function.grid.with_shape(volume.shape) if params.upsample > 1 else function.grid

    ctx.progress(stage="write", fraction=0.95, message="volume.h5")
    params_json = params.model_dump(mode="json", by_alias=True)
    # under the parameters' public names (``lambda``, not the dataclass field ``lam``)
    resolved = {"preset": preset, **_public_names(settings.to_dict())}
    # The file's geometry describes the grid actually sampled (finer with ``upsample``).
    geometry_json = dict(ds.geometry_json)
    geometry_json["volume"] = {"shape": list(grid.shape), "voxel_size": list(grid.voxel_size)}
    write_volume(
        ctx.artifact("volume.h5"),
        volume,
        geometry_json,
        algorithm="siren",
        algorithm_version=entry.version,
        params=params_json,
        voxel_size=list(grid.voxel_size),
        extra_attrs={
            "settings": resolved,
            "center_offset_used": ds.meta.get("center_offset_used"),
            "rows": ds.meta.get("rows"),
        },
    )
    with atomic_path(ctx.artifact(WEIGHTS)) as tmp:
        config = save_function(function, tmp)
    write_json(ctx.artifact(CONFIG), config | {"settings": resolved})
    summary: dict[str, Any] = {
        "algorithm": "siren",
        "algorithm_version": entry.version,
        "preset": preset,
        "settings": resolved,
        "shape": list(volume.shape),
        "iterations": result.iterations,
        "stopped_early": result.stopped_early,
        "seconds_per_iteration": round(result.seconds_per_iteration, 5),
        "final_loss": result.convergence[-1]["loss"] if result.convergence else None,
        "center_offset_used": ds.meta.get("center_offset_used"),
        "center_offset_method": ds.meta.get("center_offset_method"),
        "rows": ds.meta.get("rows"),
        "seconds": round(time.perf_counter() - start, 3),
        "warnings": list(ds.meta.get("warnings", [])),
    }
    write_convergence(ctx.artifact("convergence.json"), result.convergence, **summary)
    ctx.progress(stage="done", fraction=1.0, message="")
    return summary
