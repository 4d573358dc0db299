"""Pipelines of the spectral jobs: ``spectral-calibrate`` (writes calibration.json) and ``spectral`` (classification.json)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from algorithms.geometry import Parallel3D
from algorithms.io.datasets import Dataset, DatasetError, load_dataset
from algorithms.io.outputs import write_convergence, write_json, write_segmentation, write_volume
from algorithms.spectral.joint import make_spectral_operators
from algorithms.spectral.library import build_library
from algorithms.spectral.materials import bin_edges_from_centers, per_cm_factor
from algorithms.spectral.screening import (
    RefitInputs,
    classify_scan,
    measure_references,
    reconstruct_scan,
)
from algorithms.spectral.simcad import Calibration, calibrate, estimate_maps
from workers.params.spectral import VERSION, SpectralCalibrateParams, SpectralParams
from workers.pipelines.context import JobContext, atomic_path

_LOAD, _RECON = 0.05, 0.9


def _energy_edges(path: Path, centers: np.ndarray) -> np.ndarray:
    """The file's /exchange/energy_edges_kev if present, else edges halfway between centres."""
    try:
        import h5py

        with h5py.File(path, "r") as f:
            if "exchange/energy_edges_kev" in f:
                edges = np.asarray(f["exchange/energy_edges_kev"][()], dtype=np.float64).ravel()
                if edges.size == centers.size + 1:
                    return edges
    except OSError:
        pass
    return bin_edges_from_centers(centers)


def _load_spectral(ctx: JobContext, row: int | None) -> tuple[Dataset, np.ndarray, Any]:
    """(dataset, sinograms (bins, angles, detector), 2D geometry)."""
    dataset = load_dataset(ctx.dataset_path, geometry=ctx.geometry)
    if dataset.kind != "spectral" or dataset.data.ndim < 3:
        raise DatasetError(
            f"{ctx.dataset_path.name} holds {dataset.kind} data of shape {dataset.data.shape}; "
            "spectral jobs need (bins, angles, rows, cols) with /exchange/energy_kev"
        )
    if dataset.energies_kev is None:
        raise DatasetError(f"{ctx.dataset_path.name} lacks /exchange/energy_kev (the bin centres)")
    geometry = dataset.geometry
    data = dataset.data
    if isinstance(geometry, Parallel3D):
        rows = data.shape[2]
        r = rows // 2 if row is None else row
        if not 0 <= r < rows:
            raise DatasetError(f"row {r} outside the detector's {rows} rows")
        data = data[:, :, r, :]
        geometry = geometry.slice_geometry()
    elif data.ndim != 3:
        raise DatasetError(f"cannot use spectral data of shape {data.shape} with a {geometry.type}")
    elif row is not None:
        raise DatasetError(
            f"row {row} was given but {geometry.type} data have a single detector row; "
            "row applies to parallel3d data only"
        )
    return dataset, np.ascontiguousarray(data), geometry


def _reconstruct(
    ctx: JobContext,
    params: SpectralCalibrateParams | SpectralParams,
    sinograms: np.ndarray,
    geometry: Any,
) -> tuple[np.ndarray, list[dict[str, Any]], float]:
    """Images (bins, ny, nx) in 1/cm, convergence records, and seconds spent."""
    start = time.perf_counter()
    images, result = reconstruct_scan(
        sinograms,
        geometry,
        method=params.regularizer,
        lam=params.lambda_value(),
        iterations=params.iterations,
        tol=params.tol,
        device=params.device,
        callback=ctx.callback(params.regularizer, _LOAD, _RECON, every=10),
        engine=params.engine,
    )
    return images * per_cm_factor(geometry.units), result.convergence, time.perf_counter() - start


def _refit_inputs(
    params: SpectralCalibrateParams | SpectralParams,
    sinograms: np.ndarray,
    geometry: Any,
    threshold: float = 0.05,
    min_region_pixels: int = 20,
) -> RefitInputs | None:
    """What ``lac_estimator="refit"`` needs (the projector comes from the per-geometry cache)."""
    if params.lac_estimator != "refit":
        return None
    projector, _ = make_spectral_operators(geometry, device=params.device)
    return RefitInputs(
        projector,
        np.asarray(sinograms, dtype=np.float32),
        per_cm_factor(geometry.units),
        threshold,
        min_region_pixels,
    )


def _write_common(
    ctx: JobContext,
    name: str,
    params: Any,
    dataset: Dataset,
    images_per_cm: np.ndarray,
    records: list[dict[str, Any]],
    seconds: float,
    units: str,
) -> None:
    """volume.h5 (bins, ny, nx) in attenuation per geometry unit, and convergence.json."""
    per_unit = images_per_cm / per_cm_factor(units)
    vs = dataset.geometry_json.get("volume", {}).get("voxel_size", 1.0)
    voxel = [float(v) for v in vs] if isinstance(vs, list) else [float(vs)] * 2
    write_volume(
        ctx.artifact("volume.h5"),
        per_unit,
        dataset.geometry_json,
        name,
        VERSION,
        params.model_dump(mode="json", by_alias=True),
        voxel_size=[1.0, *voxel[-2:]],
        extra_attrs={"axes": ["bin", "y", "x"], "energy_kev": dataset.energies_kev},
    )
    write_convergence(
        ctx.artifact("convergence.json"),
        records,
        iterations=len(records),
        seconds=seconds,
        regularizer=params.regularizer,
        **{"lambda": params.lambda_value()},
    )


def _check_rois(references: list[dict[str, Any]], shape: tuple[int, ...]) -> None:
    """Every reference ROI must cover pixels of the volume: found before the reconstruction."""
    from algorithms.spectral.classify import circular_mask

    for ref in references:
        roi = ref["roi"]
        if not circular_mask(shape[-2:], tuple(roi["center"]), roi["radius"]).any():  # type: ignore[arg-type]
            raise DatasetError(
                f"reference {ref['name']!r}: its roi (centre {list(roi['center'])}, radius "
                f"{roi['radius']}) lies outside the {list(shape[-2:])} volume"
            )


def run_calibrate(ctx: JobContext, params: SpectralCalibrateParams) -> dict[str, Any]:
    """Reconstruct the reference scan, measure each rod's mean LACs and fit SIMCAD's model."""
    start = time.perf_counter()
    ctx.progress(stage="load", fraction=0.0)
    dataset, sinograms, geometry = _load_spectral(ctx, params.row)
    refs = [r.model_dump() for r in params.references]
    _check_rois(refs, tuple(geometry.volume.shape))
    ctx.progress(stage="load", fraction=_LOAD)
    images, records, recon_s = _reconstruct(ctx, params, sinograms, geometry)
    measured = measure_references(
        images, refs, params.erosion, _refit_inputs(params, sinograms, geometry)
    )
    energies = np.asarray(dataset.energies_kev, dtype=np.float64)
    try:
        calibration = calibrate(
            measured,
            energies,
            zeff_exponent=params.zeff_exponent,
            energy_edges_kev=_energy_edges(ctx.dataset_path, energies),
        )
    except ValueError as exc:  # e.g. a reference roi on air: the input's fault (exit 2, 422)
        raise DatasetError(f"cannot calibrate on these references: {exc}") from None
    calibration.meta = {
        "algorithm": "spectral-calibrate",
        "algorithm_version": VERSION,
        "regularizer": params.regularizer,
        "lambda": params.lambda_value(),
        "voxel_size_mm": voxel_size_mm(geometry),
        "projections": int(sinograms.shape[1]),
        "dataset": ctx.dataset_path.name,
    }
    _write_common(
        ctx, "spectral-calibrate", params, dataset, images, records, recon_s, geometry.units
    )
    doc = calibration.to_json()
    write_json(ctx.artifact("calibration.json"), doc)
    ctx.progress(stage="done", fraction=1.0)
    return {
        "calibration_id": doc["id"],
        "n": calibration.n,
        "zeff_exponent": calibration.zeff_exponent,
        "materials": len(measured),
        "rho_e_mean_abs_relative": calibration.residuals["rho_e_mean_abs_relative"],
        "z_eff_mean_abs_relative": calibration.residuals["z_eff_mean_abs_relative"],
        "warnings": calibration.residuals.get("warnings", []),
        "lambda_used": params.lambda_value(),
        "iterations": len(records),
        "seconds": time.perf_counter() - start,
    }


def load_calibration(ctx: JobContext, reference: str) -> tuple[Calibration, str]:
    """Resolve the ``calibration`` parameter (path or id) and validate the file."""
    # A calibration that cannot be used is bad input (CLI exit 2), found before any work.
    try:
        path = ctx.resolve_reference(reference)
    except (KeyError, FileNotFoundError) as exc:
        raise DatasetError(f"calibration {reference!r} not found: {exc}") from exc
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"calibration {reference!r} not found (no file {path})") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(
            f"calibration {reference!r} is not a calibration.json (unreadable JSON: {exc})"
        ) from None
    try:
        calibration = Calibration.from_json(doc)
    except (ValueError, KeyError, TypeError) as exc:
        raise DatasetError(f"calibration {reference!r}: {exc}") from None
    # The id is a hash of the content: a calibration edited after it was made is refused, so a
    # screening decision always names the calibration it really used.
    if doc.get("id") is not None and doc["id"] != calibration.id:
        raise DatasetError(
            f"calibration {reference!r} was changed after it was made: its id {doc['id']!r} "
            f"does not match its content ({calibration.id!r}); run spectral-calibrate again"
        )
    return calibration, str(doc.get("id") or calibration.id)


def voxel_size_mm(geometry: Any) -> list[float]:
    """In-plane voxel size [vy, vx] in millimetres (pixel-like units count as mm)."""
    mm_per_unit = 10.0 / per_cm_factor(geometry.units)
    return [float(v) * mm_per_unit for v in geometry.volume.voxel_size[-2:]]


def settings_mismatch(meta: dict[str, Any], params: SpectralParams, geometry: Any) -> str | None:
    """Why a calibration does not apply to this reconstruction, or None.

    A calibration absorbs the reconstruction's bias (regularised LACs come out a few per cent
    low, by an amount that depends on the regulariser, λ and the voxel size: 5-7 % at 36 keV
    for the same pixel image at 0.5 mm instead of 1 mm), so it holds only for the settings it
    was made with; applied to others it misclassified water as a threat and missed one.
    Calibrations that do not record a setting are not checked on it.
    """
    if "regularizer" in meta and meta["regularizer"] != params.regularizer:
        return (
            f"the calibration was made with regularizer {meta['regularizer']!r}, this scan uses "
            f"{params.regularizer!r}; calibrate with the settings you screen with"
        )
    lam = meta.get("lambda")
    if isinstance(lam, int | float) and not np.isclose(lam, params.lambda_value(), rtol=1e-6):
        return (
            f"the calibration was made with lambda {lam:g}, this scan uses "
            f"{params.lambda_value():g}; calibrate with the settings you screen with"
        )
    made = meta.get("voxel_size_mm")
    here = voxel_size_mm(geometry)
    if isinstance(made, list) and len(made) == 2 and not np.allclose(made, here, rtol=0.01):
        return (
            f"the calibration scan had {made[0]:g} x {made[1]:g} mm pixels, this scan "
            f"{here[0]:g} x {here[1]:g} mm; the reconstruction's bias depends on the pixel "
            "size: calibrate at the pixel size you screen with"
        )
    return None


def run_classify(ctx: JobContext, params: SpectralParams) -> dict[str, Any]:
    """Reconstruct, segment, estimate (rho_e, Zeff) per region, match and decide."""
    start = time.perf_counter()
    calibration, calibration_id = load_calibration(ctx, params.calibration)
    library, rules = build_library(params.materials, params.library)
    if params.rules is not None:
        rules.update(params.rules.model_dump(exclude_none=True))
    if params.min_region_pixels is not None:
        rules["min_region_pixels"] = params.min_region_pixels
    ctx.progress(stage="load", fraction=0.0)
    dataset, sinograms, geometry = _load_spectral(ctx, params.row)
    energies = np.asarray(dataset.energies_kev, dtype=np.float64)
    ctx.progress(stage="load", fraction=_LOAD)
    images, records, recon_s = _reconstruct(ctx, params, sinograms, geometry)
    mismatch = settings_mismatch(calibration.meta, params, geometry)
    if (
        mismatch is not None
        or energies.shape != calibration.energy_kev.shape
        or not np.allclose(energies, calibration.energy_kev, atol=0.05)
    ):
        regions: list[dict[str, Any]] = []
        if mismatch is not None:
            reason = mismatch
        elif energies.shape != calibration.energy_kev.shape:
            reason = (
                f"the data's {energies.size} energy bins differ from the calibration's "
                f"{calibration.energy_kev.size}"
            )
        else:
            shift = float(np.max(np.abs(energies - calibration.energy_kev)))
            reason = (
                f"the data's energy bin centres differ from the calibration's "
                f"(by up to {shift:.2f} keV)"
            )
        decision = {"decision": "abort", "reason": reason}
        labels = np.zeros(images.shape[1:], dtype=np.int32)
    else:
        regions, decision, labels = classify_scan(
            images,
            calibration,
            library,
            rules,
            threshold=params.threshold,
            erosion=params.erosion,
            refit=_refit_inputs(
                params,
                sinograms,
                geometry,
                params.threshold,
                int(rules.get("min_region_pixels", 20)),
            ),
        )
    per_unit = images / per_cm_factor(geometry.units)
    mean_image = per_unit.mean(axis=0)
    attenuations = [0.0] + [
        float(mean_image[labels == k].mean()) if np.any(labels == k) else 0.0
        for k in range(1, int(labels.max()) + 1)
    ]
    _write_common(ctx, "spectral", params, dataset, images, records, recon_s, geometry.units)
    write_segmentation(
        ctx.artifact("segmentation.h5"),
        np.minimum(labels, 255),
        np.asarray(attenuations, dtype=np.float32),
        geometry_json=dataset.geometry_json,
        extra_attrs={
            "algorithm": "spectral",
            "algorithm_version": VERSION,
            "params": params.model_dump(mode="json", by_alias=True),
        },
    )
    if params.maps:
        import h5py

        rho_map, z_map = estimate_maps(calibration, images)
        with atomic_path(ctx.artifact("material_maps.h5")) as tmp, h5py.File(tmp, "w") as f:
            f["rho_e"] = rho_map
            f["z_eff"] = z_map
            f.attrs["zeff_exponent"] = calibration.zeff_exponent
    seconds = time.perf_counter() - start
    doc = {
        "algorithm": "spectral",
        "algorithm_version": VERSION,
        "params": params.model_dump(mode="json", by_alias=True),
        "decision": decision["decision"],
        "reason": decision["reason"],
        "warnings": decision.get("warnings", []),
        "regions": regions,
        "calibration": {
            "id": calibration_id,
            "n": calibration.n,
            "zeff_exponent": calibration.zeff_exponent,
            "zeff_convention": calibration.zeff_convention,
        },
        "energy_kev": [float(e) for e in energies],
        "units": {"lac": "1/cm", "rho_e": "mol e-/cm^3", "centroid": "volume pixels [row, col]"},
        "processing_time_s": seconds,
        "reconstruction_time_s": recon_s,
    }
    write_json(ctx.artifact("classification.json"), doc)
    ctx.progress(stage="done", fraction=1.0)
    return {
        "decision": decision["decision"],
        "reason": decision["reason"],
        "regions": len(regions),
        "alarms": sum(1 for r in regions if r["alarm"]),
        "calibration_id": calibration_id,
        "seconds": seconds,
        "warnings": [*dataset.meta.get("warnings", []), *decision.get("warnings", [])],
    }


def run(ctx: JobContext, params: SpectralParams | SpectralCalibrateParams) -> dict[str, Any]:
    """Entry point of both spectral jobs (dispatch on the parameter model)."""
    if isinstance(params, SpectralCalibrateParams):
        return run_calibrate(ctx, params)
    if isinstance(params, SpectralParams):
        return run_classify(ctx, params)
    raise TypeError(f"unexpected parameters {type(params).__name__}")
