"""End-to-end steps shared by the jobs and the benchmark: reconstruct a scan, calibrate on rods, classify a bag."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from algorithms.progress import Callback
from algorithms.recon.result import ReconResult
from algorithms.spectral.classify import (
    circular_mask,
    classify_regions,
    region_statistics,
    segment_regions,
)
from algorithms.spectral.joint import make_spectral_operators, reconstruct_bins
from algorithms.spectral.materials import Material
from algorithms.spectral.simcad import Calibration, Reference, calibrate


def reconstruct_scan(
    sinograms: np.ndarray,
    geometry: Any,
    *,
    method: str = "linf_vtv",
    lam: float = 30.0,
    iterations: int | None = None,
    tol: float = 1e-4,
    device: str = "cpu",
    callback: Callback | None = None,
) -> tuple[np.ndarray, ReconResult]:
    """(bins, angles, detector) line integrals -> (bins, ny, nx) float32 LACs per geometry unit."""
    data = np.asarray(sinograms, dtype=np.float32)
    if data.ndim != 3:
        raise ValueError(
            f"spectral sinograms must be (bins, angles, detector), got shape {data.shape}"
        )
    if not np.all(np.isfinite(data)):
        raise ValueError("spectral sinograms contain NaN or infinite values")
    projector, gradient = make_spectral_operators(geometry, device=device)
    p = torch.from_numpy(data).to(projector.device)
    result = reconstruct_bins(
        projector,
        gradient,
        p,
        method=method,
        lam=lam,
        iterations=iterations,
        tol=tol,
        callback=callback,
    )
    return result.image.detach().cpu().numpy().astype(np.float32), result


def parse_references(references: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Validate ``references`` entries {name, formula, density, roi: {center: [r, c], radius}}."""
    from algorithms.spectral.materials import electron_density

    if not isinstance(references, list) or len(references) < 3:
        raise ValueError("references must be a list of at least three reference materials")
    out = []
    for k, ref in enumerate(references):
        if not isinstance(ref, dict):
            raise ValueError(f"reference {k} must be an object")
        missing = [key for key in ("name", "formula", "density", "roi") if key not in ref]
        if missing:
            raise ValueError(f"reference {ref.get('name', k)!r} lacks {missing}")
        roi = ref["roi"]
        try:
            center = [float(v) for v in roi["center"]]
            radius = float(roi["radius"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"reference {ref['name']!r}: roi must be {{'center': [row, col], 'radius': r}}"
            ) from exc
        if len(center) != 2 or not radius > 0:
            raise ValueError(
                f"reference {ref['name']!r}: roi needs a [row, col] centre and a positive radius"
            )
        try:
            electron_density(str(ref["formula"]), float(ref["density"]))
        except ValueError as exc:
            raise ValueError(f"reference {ref['name']!r}: {exc}") from exc
        out.append(
            {
                "name": str(ref["name"]),
                "formula": str(ref["formula"]),
                "density": float(ref["density"]),
                "center": center,
                "radius": radius,
            }
        )
    return out


def measure_references(
    images_per_cm: np.ndarray, references: list[dict[str, Any]], erosion: int = 2
) -> list[Reference]:
    """Mean LACs inside each reference's circular ROI (eroded) -> SIMCAD references."""
    shape = images_per_cm.shape[1:]
    refs = []
    for ref in parse_references(references):
        mask = circular_mask(shape, tuple(ref["center"]), ref["radius"])  # type: ignore[arg-type]
        if mask.sum() == 0:
            raise ValueError(f"reference {ref['name']!r}: its roi lies outside the {shape} volume")
        mean, std, _, count = region_statistics(images_per_cm, mask, erosion)
        refs.append(Reference(ref["name"], ref["formula"], ref["density"], mean, std, count))
    return refs


def calibrate_scans(
    scans: list[tuple[np.ndarray, list[dict[str, Any]]]],
    energy_kev: np.ndarray,
    *,
    energy_edges_kev: np.ndarray | None = None,
    zeff_exponent: float | str = "self-consistent",
    erosion: int = 2,
) -> Calibration:
    """Calibrate on one or more reconstructed scans (images in 1/cm, their references)."""
    refs: list[Reference] = []
    for images, references in scans:
        refs.extend(measure_references(images, references, erosion))
    return calibrate(
        refs, energy_kev, zeff_exponent=zeff_exponent, energy_edges_kev=energy_edges_kev
    )


def classify_scan(
    images_per_cm: np.ndarray,
    calibration: Calibration,
    library: list[Material],
    rules: dict[str, Any],
    *,
    threshold: float = 0.05,
    erosion: int = 2,
) -> tuple[list[dict[str, Any]], dict[str, Any], np.ndarray]:
    """Segment, estimate and decide: (regions, decision, labels)."""
    labels = segment_regions(images_per_cm, threshold, int(rules.get("min_region_pixels", 20)))
    regions, decision = classify_regions(
        images_per_cm, labels, calibration, library, rules, erosion
    )
    return regions, decision, labels
