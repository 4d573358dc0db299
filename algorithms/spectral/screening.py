"""End-to-end steps shared by the jobs and the benchmark: reconstruct a scan, calibrate on rods, classify a bag."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from algorithms.geometry import rescaled
from algorithms.progress import Callback
from algorithms.recon.result import ReconResult
from algorithms.spectral.classify import (
    circular_mask,
    classify_regions,
    refit_region_lacs,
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
    tol: float = 2e-3,
    device: str = "cpu",
    callback: Callback | None = None,
    engine: str = "auto",
) -> tuple[np.ndarray, ReconResult]:
    """(bins, angles, detector) line integrals -> (bins, ny, nx) float32 LACs per geometry unit."""
    data = np.asarray(sinograms, dtype=np.float32)
    if data.ndim != 3:
        raise ValueError(
            f"spectral sinograms must be (bins, angles, detector), got shape {data.shape}"
        )
    if not np.all(np.isfinite(data)):
        raise ValueError("spectral sinograms contain NaN or infinite values")
    # Reconstruct in millimetres whatever the geometry's unit: the regulariser weights (and
    # their defaults, tuned in mm) then mean the same for the same physical scan written in cm
    # or m (in cm the images were 10x larger against the same data term: over-regularised).
    mm_per_unit = _mm_per_unit(geometry.units)
    if mm_per_unit != 1.0:
        geometry = rescaled(geometry, mm_per_unit, "mm")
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
        engine=engine,
    )
    images = result.image.detach().cpu().numpy() * mm_per_unit  # 1/mm -> 1/unit
    return images.astype(np.float32), result


def _mm_per_unit(units: str) -> float:
    """Millimetres per geometry unit (pixel-like units count as mm: they carry no length)."""
    from algorithms.io.gltf import UNIT_TO_METRES

    key = units.strip().lower()
    if key in ("px", "pixel", "voxel"):
        return 1.0
    return UNIT_TO_METRES[key] / 1e-3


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
    images_per_cm: np.ndarray,
    references: list[dict[str, Any]],
    erosion: int = 2,
    refit: RefitInputs | None = None,
) -> list[Reference]:
    """LACs of each reference -> SIMCAD references.

    Without ``refit``: the mean inside the reference's circular ROI (eroded). With it: the
    scan is segmented like a bag (``classify_scan``), the region that holds most of the ROI is
    the reference's, and its LACs are refitted to the sinograms (``refit_region_lacs``), so
    calibration and classification measure LACs the same way; an ROI on no region falls back
    to its mean.
    """
    shape = images_per_cm.shape[1:]
    labels = lacs = None
    if refit is not None:
        labels = segment_regions(images_per_cm, refit.threshold, refit.min_region_pixels)
        lacs = refit.region_lacs(images_per_cm, labels, erosion)
    refs = []
    for ref in parse_references(references):
        mask = circular_mask(shape, tuple(ref["center"]), ref["radius"])  # type: ignore[arg-type]
        if mask.sum() == 0:
            raise ValueError(f"reference {ref['name']!r}: its roi lies outside the {shape} volume")
        mean, std, _, count = region_statistics(images_per_cm, mask, erosion)
        if labels is not None and lacs is not None:
            inside = labels[mask]
            hits = np.bincount(inside, minlength=int(labels.max()) + 1)
            hits[0] = 0
            label = int(np.argmax(hits))
            if label > 0 and hits[label] >= 0.5 * mask.sum():
                mean, sem = lacs[0][label - 1], lacs[1][label - 1]
                # the refit's standard error, expressed as a per-pixel spread for the weights
                std = sem * np.sqrt(max(count, 1))
        refs.append(Reference(ref["name"], ref["formula"], ref["density"], mean, std, count))
    return refs


@dataclass(frozen=True)
class RefitInputs:
    """What the LAC refit needs: the scan's projector (volume -> line integrals), its sinograms
    (bins, angles, detector), the images' per-unit -> per-cm factor and the segmentation setting."""

    projector: Any
    sinograms: np.ndarray
    per_cm: float
    threshold: float = 0.05
    min_region_pixels: int = 20

    def region_lacs(
        self, images_per_cm: np.ndarray, labels: np.ndarray, erosion: int
    ) -> tuple[np.ndarray, np.ndarray]:
        def forward(x: np.ndarray) -> np.ndarray:
            t = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
            return self.projector.forward(t).detach().cpu().numpy()

        lac, sem = refit_region_lacs(
            images_per_cm / self.per_cm, labels, forward, self.sinograms, erosion
        )
        return lac * self.per_cm, sem * self.per_cm


def calibrate_scans(
    scans: list[tuple[np.ndarray, list[dict[str, Any]]]],
    energy_kev: np.ndarray,
    *,
    energy_edges_kev: np.ndarray | None = None,
    zeff_exponent: float | str = "self-consistent",
    erosion: int = 2,
    refits: list[RefitInputs] | None = None,
) -> Calibration:
    """Calibrate on one or more reconstructed scans (images in 1/cm, their references).

    ``refits``: one ``RefitInputs`` per scan to refit the references' LACs to the data.
    """
    refs: list[Reference] = []
    for k, (images, references) in enumerate(scans):
        refit = None if refits is None else refits[k]
        refs.extend(measure_references(images, references, erosion, refit))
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
    refit: RefitInputs | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any], np.ndarray]:
    """Segment, estimate and decide: (regions, decision, labels).

    With ``refit`` each region's LACs are refitted to the sinograms (``refit_region_lacs``);
    without it they are the region's eroded mean.
    """
    labels = segment_regions(images_per_cm, threshold, int(rules.get("min_region_pixels", 20)))
    lacs = None if refit is None else refit.region_lacs(images_per_cm, labels, erosion)
    regions, decision = classify_regions(
        images_per_cm, labels, calibration, library, rules, erosion, region_lacs=lacs
    )
    return regions, decision, labels
