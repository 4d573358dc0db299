"""Regions from the joint reconstruction, their (rho_e, Zeff), library matches and the screening decision.

Segmentation (documented choice): the bin-mean LAC image thresholded at a physical level
(0.05 /cm by default), then 8-connected components; components under ``min_region_pixels``
are dropped (touching objects merge into one region: a known limit). Each region's LACs are averaged after eroding it by
``erosion`` pixels (away from blurred boundaries, the paper's "mean LAC over the region"), and
their per-bin standard errors weight the SIMCAD fit. The decision is ``alarm``, ``clear`` or
``abort``, always with a reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from algorithms.spectral.materials import Material
from algorithms.spectral.simcad import Calibration, estimate


def segment_regions(
    lac_images_per_cm: np.ndarray, threshold: float = 0.05, min_region_pixels: int = 20
) -> np.ndarray:
    """Labels (ny, nx) int32 of the objects in (bins, ny, nx) LAC images in 1/cm (0 = air).

    Foreground: the bin-mean LAC above ``threshold`` (1/cm; air is ~0.0002, the lightest
    library material ~0.1, so 0.05 sits clear of both and of sparse-view streaks); objects are
    its 8-connected components of at least ``min_region_pixels`` pixels, labelled in raster order.
    A fixed physical threshold, not k-means: a bag with metal would otherwise pull a two-class
    split above the light liquids.
    """
    if not threshold > 0:
        raise ValueError(f"the segmentation threshold must be positive, got {threshold!r}")
    mean_image = np.asarray(lac_images_per_cm, dtype=np.float64).mean(axis=0)
    components, count = ndimage.label(mean_image > threshold, structure=np.ones((3, 3), bool))
    labels = np.zeros(mean_image.shape, dtype=np.int32)
    if count == 0:
        return labels
    sizes = np.bincount(components.ravel(), minlength=count + 1)
    keep = np.flatnonzero(sizes >= min_region_pixels)
    keep = keep[keep > 0]
    lookup = np.zeros(count + 1, dtype=np.int32)
    lookup[keep] = np.arange(1, keep.size + 1, dtype=np.int32)
    return lookup[components]


def circular_mask(shape: tuple[int, int], center: tuple[float, float], radius: float) -> np.ndarray:
    """Pixels whose centres lie within ``radius`` of ``center`` ([row, col] in volume pixels)."""
    rows, cols = np.ogrid[0 : shape[0], 0 : shape[1]]
    return (rows - center[0]) ** 2 + (cols - center[1]) ** 2 <= radius * radius


def region_statistics(
    lac_images: np.ndarray, mask: np.ndarray, erosion: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Mean LAC per bin, its standard deviation and standard error, and the pixel count used.

    The mask is eroded by ``erosion`` pixels first (kept un-eroded if erosion would empty it).
    """
    core = ndimage.binary_erosion(mask, iterations=erosion) if erosion > 0 else mask
    if core.sum() < 4:
        core = mask
    values = np.asarray(lac_images, dtype=np.float64)[:, core]
    count = int(values.shape[1])
    if count == 0:
        raise ValueError("empty region")
    mean = values.mean(axis=1)
    std = values.std(axis=1, ddof=1) if count > 1 else np.zeros_like(mean)
    return mean, std, std / math.sqrt(count), count


@dataclass(frozen=True)
class Match:
    material: Material | None
    distance: float


def nearest_material(
    rho_e: float, z_eff: float, library: list[Material], zeff_exponent: float
) -> Match:
    """Nearest library material in relative (rho_e, Zeff) distance sqrt(drho^2 + dZ^2).

    Library values are computed from composition on the calibration's Zeff convention, so the
    comparison never mixes conventions.
    """
    if not (math.isfinite(rho_e) and math.isfinite(z_eff)) or not library:
        return Match(None, float("inf"))
    best, best_d = None, float("inf")
    for m in library:
        rm, zm = m.rho_e(), m.z_eff(zeff_exponent)
        d = math.hypot((rho_e - rm) / rm, (z_eff - zm) / zm)
        if d < best_d:
            best, best_d = m, d
    return Match(best, best_d)


def _box_bounds(box: dict[str, Any], library: list[Material], zeff_exponent: float):  # noqa: ANN202
    """(rho_lo, rho_hi, z_lo, z_hi) of a rule box on the calibration's convention, or None if n/a."""
    if "materials" in box:
        by_name = {m.name: m for m in library}
        missing = [n for n in box["materials"] if n not in by_name]
        if missing:
            raise ValueError(f"alarm box {box.get('name')!r} names unknown materials {missing}")
        margin = float(box.get("margin", 0.02))
        rhos = [by_name[n].rho_e() for n in box["materials"]]
        zs = [by_name[n].z_eff(zeff_exponent) for n in box["materials"]]
        return (
            min(rhos) * (1 - margin),
            max(rhos) * (1 + margin),
            min(zs) * (1 - margin),
            max(zs) * (1 + margin),
        )
    try:
        (r_lo, r_hi), (z_lo, z_hi) = box["rho_e"], box["z_eff"]
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"alarm box {box!r} needs 'materials' or 'rho_e'/'z_eff' ranges") from exc
    l_box = box.get("zeff_exponent")
    if l_box is not None and abs(float(l_box) - zeff_exponent) > 1e-6:
        return None  # drawn on another Zeff convention: not comparable
    return (float(r_lo), float(r_hi), float(z_lo), float(z_hi))


def classify_regions(
    lac_images_per_cm: np.ndarray,
    labels: np.ndarray,
    calibration: Calibration,
    library: list[Material],
    rules: dict[str, Any],
    erosion: int = 2,
    region_lacs: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-region classification entries (contract §3) and the decision {"decision", "reason"}.

    ``region_lacs``: (lac, standard error), each (regions, bins) in 1/cm, from
    ``refit_region_lacs``; without it a region's LACs are its eroded mean.
    """
    if lac_images_per_cm.shape[0] != calibration.bins:
        return [], {
            "decision": "abort",
            "reason": f"data has {lac_images_per_cm.shape[0]} energy bins, calibration {calibration.bins}",
        }
    threat_categories = set(rules.get("threat_categories", ["threat", "simulant"]))
    max_distance = float(rules.get("max_match_distance", 0.05))
    max_lac = float(rules.get("max_lac_per_cm", float("inf")))
    boxes = [
        (b, _box_bounds(b, library, calibration.zeff_exponent)) for b in rules.get("boxes", [])
    ]
    regions: list[dict[str, Any]] = []
    alarms: list[str] = []
    aborts: list[str] = []
    z_refs = [float(r["z_eff"]) for r in calibration.references if "z_eff" in r]
    z_span = (min(z_refs), max(z_refs)) if z_refs else (-np.inf, np.inf)
    for label in range(1, int(labels.max()) + 1):
        mask = labels == label
        if not mask.any():
            continue
        mean, std, sem, count = region_statistics(lac_images_per_cm, mask, erosion)
        if region_lacs is not None:
            mean, sem = region_lacs[0][label - 1], region_lacs[1][label - 1]
        est = estimate(calibration, mean, sem)
        match = nearest_material(est.rho_e, est.z_eff, library, calibration.zeff_exponent)
        rows, cols = np.nonzero(mask)
        entry: dict[str, Any] = {
            "region": label,
            "pixels": int(mask.sum()),
            "pixels_used": count,
            "centroid": [float(rows.mean()), float(cols.mean())],
            "lac": [float(v) for v in mean],
            "lac_std": [float(v) for v in std],
            "rho_e": {"value": _finite(est.rho_e), "uncertainty": _finite(est.rho_e_std)},
            "z_eff": {"value": _finite(est.z_eff), "uncertainty": _finite(est.z_eff_std)},
            "fit_residual": _finite(est.residual),
            # outside the references' Zeff the calibration's power law is extrapolated
            "extrapolated": bool(not z_span[0] <= est.z_eff <= z_span[1]),
            "match": {
                "material": None if match.material is None else match.material.name,
                "category": None if match.material is None else match.material.category,
                "distance": _finite(match.distance),
                "within_tolerance": bool(match.distance <= max_distance),
            },
            "alarm": False,
            "alarm_reasons": [],
        }
        reasons: list[str] = entry["alarm_reasons"]
        if float(mean.mean()) > max_lac:
            aborts.append(
                f"region {label} is too dense to see through (mean LAC {mean.mean():.2f}/cm)"
            )
        elif not est.valid:
            aborts.append(f"region {label} gives an unphysical (rho_e, Zeff) estimate")
        else:
            if (
                match.material is not None
                and match.distance <= max_distance
                and match.material.category in threat_categories
            ):
                reasons.append(f"matches {match.material.category} {match.material.name}")
            for box, bounds in boxes:
                if bounds is None:
                    continue
                r_lo, r_hi, z_lo, z_hi = bounds
                if r_lo <= est.rho_e <= r_hi and z_lo <= est.z_eff <= z_hi:
                    reasons.append(f"inside alarm box {box.get('name', 'unnamed')!r}")
        entry["alarm"] = bool(reasons)
        if reasons:
            alarms.append(f"region {label}: {'; '.join(reasons)}")
        regions.append(entry)
    notes = _region_warnings(regions, labels, max_distance)
    notes += [
        f"alarm box {box.get('name', 'unnamed')!r} is drawn for Zeff exponent "
        f"{box.get('zeff_exponent')}, the calibration uses {calibration.zeff_exponent:.3g}: it "
        "was not applied"
        for box, bounds in boxes
        if bounds is None
    ]
    decision: dict[str, Any]
    if aborts:
        decision = {"decision": "abort", "reason": "; ".join(aborts)}
    elif alarms:
        decision = {"decision": "alarm", "reason": "; ".join(alarms)}
    elif not regions:
        decision = {"decision": "clear", "reason": "no object found in the slice"}
    else:
        decision = {
            "decision": "clear",
            "reason": f"{len(regions)} region(s), none matches a threat rule",
        }
    decision["warnings"] = notes
    return regions, decision


FOV_MARGIN_PIXELS = 1.5  # a region within this of the inscribed circle's edge "reaches" it


def _region_warnings(
    regions: list[dict[str, Any]], labels: np.ndarray, max_distance: float
) -> list[str]:
    """What an operator must look at even when the decision is clear: a region that matches no
    library material (an unknown substance, or objects merged into one region), and a region
    reaching the edge of the field of view (the circle inscribed in the grid, where the views
    stop covering the slice: its values are unreliable, a threat there was read 16 % off)."""
    ny, nx = labels.shape
    yy, xx = np.mgrid[0:ny, 0:nx]
    radius = np.hypot(yy - (ny - 1) / 2.0, xx - (nx - 1) / 2.0)
    edge = min(ny, nx) / 2.0 - FOV_MARGIN_PIXELS
    notes = []
    for entry in regions:
        label = int(entry["region"])
        if np.any(radius[labels == label] > edge):
            notes.append(
                f"region {label} reaches the edge of the field of view: its values are "
                "unreliable; rescan with the object inside"
            )
        match = entry["match"]
        if not entry["alarm"] and not match["within_tolerance"]:
            nearest = match["material"] or "none"
            notes.append(
                f"region {label} matches no library material (nearest {nearest} at relative "
                f"distance {match['distance'] if match['distance'] is not None else 'n/a'}): "
                "an unknown substance, or objects touching each other; inspect it"
            )
    return notes


def _finite(value: float) -> float | None:
    """JSON has no NaN/inf: report them as null."""
    return float(value) if math.isfinite(value) else None


ESTIMATORS = ("refit", "mean")


def region_templates(
    mean_image: np.ndarray, labels: np.ndarray, erosion: int = 2, reach: int = 2
) -> np.ndarray:
    """Soft occupancy templates (regions, ny, nx) of the labelled regions for the LAC refit.

    Each region's template is the bin-mean image divided by the region's level (the median over
    its core, the region eroded by ``erosion``), clipped to [0, 1], on the region grown by
    ``reach`` pixels (every grown pixel goes to its nearest region). A blurred edge then keeps
    the fraction of the object it holds, so the template's area is the object's to sub-pixel
    precision, not the threshold's pixel count.
    """
    count = int(labels.max())
    ny, nx = labels.shape
    if count == 0:
        return np.zeros((0, ny, nx), dtype=np.float32)
    dist, (ri, ci) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
    grown = labels[ri, ci]
    grown[dist > reach] = 0
    out = np.zeros((count, ny, nx), dtype=np.float32)
    for label in range(1, count + 1):
        mask = labels == label
        core = ndimage.binary_erosion(mask, iterations=erosion) if erosion > 0 else mask
        if core.sum() < 4:
            core = mask
        level = float(np.median(mean_image[core]))
        support = grown == label
        if level <= 0:
            out[label - 1][mask] = 1.0
            continue
        t = np.clip(mean_image / level, 0.0, 1.0)
        t[core] = 1.0
        out[label - 1][support] = t[support]
    return out


def refit_region_lacs(
    images: np.ndarray,
    labels: np.ndarray,
    forward: Any,
    sinograms: np.ndarray,
    erosion: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-region LACs per bin fitted to the measured line integrals (data-consistent debiasing).

    The regularised reconstruction shrinks the contrast of small regions and streaks bias their
    means; the segmentation, though, is good. So keep the regions' shapes (soft templates, see
    ``region_templates``) and the reconstruction outside them, and solve, per bin k,
    min_a ||sum_r a_rk A t_r - (p_k - A u_k^rest)||^2 (least squares, a few unknowns per bin,
    thousands of rays): the LAC of a region is then what the data say it is, whatever the
    regulariser did to it. ``forward`` maps (regions or bins, ny, nx) images to their
    (…, angles, detector) projections in the sinograms' units; ``images`` are in those units too.
    Returns (lac (regions, bins), standard error (regions, bins)).
    """
    bins = images.shape[0]
    count = int(labels.max())
    if count == 0:
        return np.zeros((0, bins)), np.zeros((0, bins))
    templates = region_templates(images.mean(axis=0), labels, erosion)
    # everything outside the regions' grown supports is taken from the reconstruction as is
    outside = ~np.any(templates > 0, axis=0)
    rest = images * outside[None]
    t_proj = np.asarray(forward(templates), dtype=np.float64).reshape(count, -1).T  # (rays, R)
    data = np.asarray(sinograms, dtype=np.float64).reshape(bins, -1)
    data = data - np.asarray(forward(rest.astype(np.float32)), dtype=np.float64).reshape(bins, -1)
    gram = t_proj.T @ t_proj
    coef, *_ = np.linalg.lstsq(t_proj, data.T, rcond=None)  # (R, bins)
    resid = data.T - t_proj @ coef
    dof = max(t_proj.shape[0] - count, 1)
    s2 = (resid * resid).sum(axis=0) / dof  # (bins,)
    try:
        inv = np.linalg.inv(gram)
    except np.linalg.LinAlgError:
        inv = np.linalg.pinv(gram)
    sem = np.sqrt(np.clip(np.diag(inv), 0.0, None)[:, None] * s2[None, :])
    return coef, sem
