"""SIMCAD: calibrate mu(E_k) = rho_e (Zeff^(n-1) p_k + c_k) (paper D eq. 28) and estimate (rho_e, Zeff).

Calibration: reference materials of known composition give rho_e (eq. 26) and Zeff (eq. 27 with
exponent l); for a trial n, each bin's p_k, c_k is the least-squares line of mu/rho_e against
Zeff^(n-1); n is the bounded 1-D minimiser of the calibration set's own classification error.
``zeff_exponent="self-consistent"`` ties l = n - 1 (the model's own exponent, ~0.3 % model
error); a number (8 reproduces the paper's tables) keeps l fixed (~2 % model error on Zeff).
Estimation: mu_k = a p_k + b c_k is linear in (a, b) = (rho_e Zeff^(n-1), rho_e), so weighted
least squares in closed form; rho_e = b, Zeff = (a/b)^(1/(n-1)).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

from algorithms.spectral.materials import effective_atomic_number, electron_density

CALIBRATION_FORMAT = "tomoseg.spectral.calibration/1"
N_BOUNDS = (2.5, 6.5)


@dataclass(frozen=True)
class Reference:
    """A reference material of a calibration: its composition, density and measured mean LACs (1/cm)."""

    name: str
    composition: str
    density: float
    lac: np.ndarray
    lac_std: np.ndarray | None = None
    pixels: int = 0


@dataclass
class Calibration:
    """Fitted basis functions p, c (per bin), exponent n, the Zeff convention, and what they came from."""

    p: np.ndarray
    c: np.ndarray
    n: float
    zeff_exponent: float
    zeff_convention: str
    energy_edges_kev: np.ndarray | None
    energy_kev: np.ndarray
    references: list[dict[str, Any]] = field(default_factory=list)
    residuals: dict[str, Any] = field(default_factory=dict)
    lac_units: str = "1/cm"
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def bins(self) -> int:
        return int(self.p.size)

    def model(self, rho_e: float, z_eff: float) -> np.ndarray:
        """Model LACs (1/cm) per bin (eq. 28)."""
        return rho_e * (z_eff ** (self.n - 1.0) * self.p + self.c)

    def to_json(self) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "format": CALIBRATION_FORMAT,
            "p": [float(v) for v in self.p],
            "c": [float(v) for v in self.c],
            "n": float(self.n),
            "zeff_exponent": float(self.zeff_exponent),
            "zeff_convention": self.zeff_convention,
            "energy_kev": [float(v) for v in self.energy_kev],
            "energy_edges_kev": None
            if self.energy_edges_kev is None
            else [float(v) for v in self.energy_edges_kev],
            "lac_units": self.lac_units,
            "materials": self.references,
            "residuals": self.residuals,
            "meta": self.meta,
        }
        body = json.dumps({k: v for k, v in doc.items() if k != "meta"}, sort_keys=True)
        doc["id"] = "cal-" + hashlib.sha256(body.encode()).hexdigest()[:16]
        return doc

    @classmethod
    def from_json(cls, doc: Any) -> Calibration:
        """Validate a calibration document; ValueError naming the first problem found."""
        if not isinstance(doc, dict):
            raise ValueError("a calibration must be a JSON object")
        if doc.get("format") != CALIBRATION_FORMAT:
            raise ValueError(
                f"not a spectral calibration (format {doc.get('format')!r}, expected {CALIBRATION_FORMAT!r})"
            )
        for key in ("p", "c", "n", "zeff_exponent", "energy_kev"):
            if key not in doc:
                raise ValueError(f"calibration lacks {key!r}")
        try:
            p = np.asarray(doc["p"], dtype=np.float64)
            c = np.asarray(doc["c"], dtype=np.float64)
            energy = np.asarray(doc["energy_kev"], dtype=np.float64)
            n = float(doc["n"])
            l_exp = float(doc["zeff_exponent"])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"calibration has non-numeric fields: {exc}") from exc
        if p.ndim != 1 or p.size < 2 or p.shape != c.shape or energy.shape != p.shape:
            raise ValueError(
                f"calibration p ({p.shape}), c ({c.shape}) and energy_kev ({energy.shape}) must be "
                "equal-length lists of at least two bins"
            )
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(c)) and math.isfinite(n)):
            raise ValueError("calibration holds NaN or infinite values")
        if not (N_BOUNDS[0] <= n <= N_BOUNDS[1]):
            raise ValueError(f"calibration exponent n = {n} outside {N_BOUNDS}")
        if not l_exp > 0:
            raise ValueError(f"calibration zeff_exponent must be positive, got {l_exp}")
        edges = doc.get("energy_edges_kev")
        edges_arr = None if edges is None else np.asarray(edges, dtype=np.float64)
        if edges_arr is not None and edges_arr.shape != (p.size + 1,):
            raise ValueError("calibration energy_edges_kev must have bins + 1 entries")
        return cls(
            p=p,
            c=c,
            n=n,
            zeff_exponent=l_exp,
            zeff_convention=str(doc.get("zeff_convention", "fixed")),
            energy_edges_kev=edges_arr,
            energy_kev=energy,
            references=list(doc.get("materials", [])),
            residuals=dict(doc.get("residuals", {})),
            lac_units=str(doc.get("lac_units", "1/cm")),
            meta=dict(doc.get("meta", {})),
        )

    @property
    def id(self) -> str:
        return str(self.to_json()["id"])


def fit_basis(
    lac: np.ndarray, rho_e: np.ndarray, z_eff: np.ndarray, n: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per bin, the least-squares line mu/rho_e = p Zeff^(n-1) + c over the references.

    lac: (materials, bins) in 1/cm; returns p, c of shape (bins,).
    """
    x = z_eff ** (n - 1.0)
    y = lac / rho_e[:, None]
    design = np.stack([x, np.ones_like(x)], axis=1)
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    return coef[0], coef[1]


def solve_ab(
    lac: np.ndarray, p: np.ndarray, c: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, b) of mu = a p + b c by weighted least squares, vectorised over leading axes of ``lac``.

    lac: (..., bins); weights: (..., bins) or (bins,) inverse variances (None: relative weighting
    1/mu^2 from the model scale, so every bin counts alike). Returns a, b and the 2x2 covariance
    (..., 2, 2) of (a, b) scaled as for standard errors with the given weights.
    """
    lac = np.asarray(lac, dtype=np.float64)
    if weights is None:
        scale = np.maximum(np.abs(lac).mean(-1, keepdims=True), 1e-12)
        w = np.broadcast_to(1.0 / scale**2, lac.shape)
    else:
        w = np.broadcast_to(np.asarray(weights, dtype=np.float64), lac.shape)
    spp = (w * p * p).sum(-1)
    spc = (w * p * c).sum(-1)
    scc = (w * c * c).sum(-1)
    spy = (w * p * lac).sum(-1)
    scy = (w * c * lac).sum(-1)
    det = spp * scc - spc * spc
    det = np.where(np.abs(det) > 0, det, np.nan)
    a = (scc * spy - spc * scy) / det
    b = (spp * scy - spc * spy) / det
    cov = (
        np.stack([np.stack([scc, -spc], -1), np.stack([-spc, spp], -1)], -2) / det[..., None, None]
    )
    return a, b, cov


def rho_z_from_ab(a: np.ndarray, b: np.ndarray, n: float) -> tuple[np.ndarray, np.ndarray]:
    """rho_e = b; Zeff = (a/b)^(1/(n-1)) (NaN where a/b is not positive: unphysical)."""
    ratio = np.where((b > 0) & (a > 0), a / np.where(b > 0, b, 1.0), np.nan)
    return b, ratio ** (1.0 / (n - 1.0))


def _fit_for_n(
    n: float, refs: list[Reference], exponent: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    lac = np.stack([r.lac for r in refs])
    rho = np.array([electron_density(r.composition, r.density) for r in refs])
    l_exp = n - 1.0 if exponent is None else exponent
    z = np.array([effective_atomic_number(r.composition, l_exp) for r in refs])
    p, c = fit_basis(lac, rho, z, n)
    a, b, _ = solve_ab(lac, p, c)
    rho_est, z_est = rho_z_from_ab(a, b, n)
    err = np.concatenate([(rho_est - rho) / rho, (z_est - z) / z])
    misfit = float(np.sqrt(np.nanmean(err**2))) if np.all(np.isfinite(err)) else 1e3
    return p, c, rho, z, misfit


def calibrate(
    references: list[Reference],
    energy_kev: np.ndarray,
    *,
    zeff_exponent: float | str = "self-consistent",
    n: float | None = None,
    energy_edges_kev: np.ndarray | None = None,
) -> Calibration:
    """Fit p, c (and n unless given) to the references' measured mean LACs (1/cm).

    ``zeff_exponent``: ``"self-consistent"`` (l = n - 1) or a number (8 = the paper's tables).
    """
    if len(references) < 3:
        raise ValueError(
            f"a calibration needs at least three reference materials, got {len(references)}"
        )
    bins = {r.lac.shape for r in references}
    if len(bins) != 1 or len(next(iter(bins))) != 1:
        raise ValueError(f"reference LACs must be 1-D of one length, got shapes {sorted(bins)}")
    if next(iter(bins))[0] != len(energy_kev):
        raise ValueError("reference LACs and energy_kev disagree on the number of bins")
    for r in references:
        if not np.all(np.isfinite(r.lac)) or np.any(r.lac <= 0):
            raise ValueError(f"reference {r.name!r} has non-positive or non-finite LACs")
    if isinstance(zeff_exponent, str):
        if zeff_exponent != "self-consistent":
            raise ValueError(
                f"zeff_exponent must be a number or 'self-consistent', got {zeff_exponent!r}"
            )
        exponent: float | None = None
    else:
        exponent = float(zeff_exponent)
        if not exponent > 0:
            raise ValueError(f"zeff_exponent must be positive, got {exponent}")
    zs = {round(effective_atomic_number(r.composition, 4.0), 6) for r in references}
    if len(zs) < 2:
        raise ValueError("the reference materials must span at least two different Zeff values")
    if n is None:
        result = minimize_scalar(
            lambda t: _fit_for_n(t, references, exponent)[4],
            bounds=N_BOUNDS,
            method="bounded",
            options={"xatol": 1e-4},
        )
        n_fit = float(result.x)
    else:
        n_fit = float(n)
    p, c, rho, z, misfit = _fit_for_n(n_fit, references, exponent)
    l_used = n_fit - 1.0 if exponent is None else exponent
    lac = np.stack([r.lac for r in references])
    model = rho[:, None] * (z[:, None] ** (n_fit - 1.0) * p[None] + c[None])
    a, b, _ = solve_ab(lac, p, c)
    rho_est, z_est = rho_z_from_ab(a, b, n_fit)
    _check_self_consistency(
        references, rho, z, rho_est, z_est, n_unconstrained=n_at_edge(n_fit, n is None)
    )
    materials = []
    for k, r in enumerate(references):
        materials.append(
            {
                "name": r.name,
                "formula": r.composition,
                "density": r.density,
                "rho_e": float(rho[k]),
                "z_eff": float(z[k]),
                "lac": [float(v) for v in r.lac],
                "lac_std": None if r.lac_std is None else [float(v) for v in r.lac_std],
                "pixels": int(r.pixels),
                "rho_e_fit": float(rho_est[k]),
                "z_eff_fit": float(z_est[k]),
            }
        )
    rel_lac = (model - lac) / lac
    residuals = {
        "lac_rms_relative": float(np.sqrt(np.mean(rel_lac**2))),
        "lac_rms_relative_per_bin": [float(v) for v in np.sqrt(np.mean(rel_lac**2, axis=0))],
        "classification_rms_relative": misfit,
        "rho_e_mean_abs_relative": float(np.mean(np.abs(rho_est - rho) / rho)),
        "z_eff_mean_abs_relative": float(np.mean(np.abs(z_est - z) / z)),
        "warnings": _calibration_warnings(n_fit, n is None, z)
        + _read_back_warning(mean_read_back_error(rho, z, rho_est, z_est)),
    }
    return Calibration(
        p=p,
        c=c,
        n=n_fit,
        zeff_exponent=float(l_used),
        zeff_convention="self-consistent" if exponent is None else "fixed",
        energy_edges_kev=None
        if energy_edges_kev is None
        else np.asarray(energy_edges_kev, dtype=np.float64),
        energy_kev=np.asarray(energy_kev, dtype=np.float64),
        references=materials,
        residuals=residuals,
    )


CALIBRATION_MAX_SELF_ERROR = 0.25  # a reference read back this far off: the scan is unusable
# The references read back this far off on average: a warning, and a refusal when n also ran
# to the edge of its range (the references disagree with one another: a wrong density the fit
# absorbed into n). Measured: sound 36-view scans 0.07-0.4 %, a sound 7-view scan 3.4 % (n 3.0);
# PTFE at half its density 4.4 % (36 views) and 7.0 % (7 views), both with n at 2.50, the edge.
CALIBRATION_MAX_MEAN_ERROR = 0.03


def _check_self_consistency(
    references: list[Any],
    rho: np.ndarray,
    z: np.ndarray,
    rho_est: np.ndarray,
    z_est: np.ndarray,
    n_unconstrained: bool = False,
) -> None:
    """Refuse a calibration that cannot read its own references back: a fit that is not
    finite or positive (e.g. two ROIs swapped), or one reference more than 25 % off (an ROI on
    air, a wrong density). Such a file would classify every bag wrongly."""
    for k, r in enumerate(references):
        fine = math.isfinite(rho_est[k]) and math.isfinite(z_est[k]) and rho_est[k] > 0
        if not fine:
            raise ValueError(
                f"reference {r.name!r} reads back as rho_e {rho_est[k]:.3g}, Zeff {z_est[k]:.3g}: "
                "its ROI or its material is probably wrong"
            )
        error = max(abs(rho_est[k] - rho[k]) / rho[k], abs(z_est[k] - z[k]) / z[k])
        if error > CALIBRATION_MAX_SELF_ERROR:
            raise ValueError(
                f"reference {r.name!r} reads back {100 * error:.0f} % off (rho_e {rho_est[k]:.3f} "
                f"for {rho[k]:.3f}, Zeff {z_est[k]:.2f} for {z[k]:.2f}): its ROI or its material "
                "is probably wrong"
            )
    if (
        n_unconstrained
        and mean_read_back_error(rho, z, rho_est, z_est) > CALIBRATION_MAX_MEAN_ERROR
    ):
        rho_err, z_err = np.abs(rho_est - rho) / rho, np.abs(z_est - z) / z
        worst = int(np.argmax(np.maximum(rho_err, z_err)))
        raise ValueError(
            f"the references read back "
            f"{100 * mean_read_back_error(rho, z, rho_est, z_est):.1f} % off on average and n "
            f"ran to the edge of its search range (most off: {references[worst].name!r}, "
            f"{100 * max(rho_err[worst], z_err[worst]):.0f} %): they disagree with one another, "
            "probably a wrong density, composition or ROI"
        )


def mean_read_back_error(
    rho: np.ndarray, z: np.ndarray, rho_est: np.ndarray, z_est: np.ndarray
) -> float:
    """The larger of the mean relative ρe and Zeff errors of the references read back."""
    return max(float(np.mean(np.abs(rho_est - rho) / rho)), float(np.mean(np.abs(z_est - z) / z)))


def n_at_edge(n_fit: float, fitted: bool) -> bool:
    """Whether the bounded search for n stopped at (within 5 % of) an edge of its range."""
    lo, hi = N_BOUNDS
    return fitted and min(n_fit - lo, hi - n_fit) < 0.05 * (hi - lo)


def _read_back_warning(mean_error: float) -> list[str]:
    if mean_error <= CALIBRATION_MAX_MEAN_ERROR:
        return []
    return [
        f"the references read back {100 * mean_error:.1f} % off on average (sound scans: under "
        "1 %): a noisy or few-view reference scan, or a reference's density or ROI is off; "
        "screening inherits this error"
    ]


def _calibration_warnings(n_fit: float, fitted: bool, z_refs: np.ndarray) -> list[str]:
    """What a screening operator should know before trusting this calibration."""
    warnings = []
    lo, hi = N_BOUNDS
    if n_at_edge(n_fit, fitted):
        # the bounded search stopped at its edge: the references do not pin n down (too few
        # views or too much noise), and Zeff away from the references' range will be biased
        warnings.append(
            f"n = {n_fit:.2f} lies at the edge of its search range [{lo}, {hi}] (typical 4-4.7): "
            "the reference scan does not constrain it; recalibrate with more views or less noise"
        )
    warnings.append(
        f"calibrated on Zeff {float(np.min(z_refs)):.2f}-{float(np.max(z_refs)):.2f}: "
        "estimates outside this range are extrapolated"
    )
    return warnings


@dataclass(frozen=True)
class Estimate:
    """(rho_e, Zeff) of one region or pixel set with standard uncertainties and the fit residual."""

    rho_e: float
    z_eff: float
    rho_e_std: float
    z_eff_std: float
    residual: float  # rms relative misfit of the model to the LACs

    @property
    def valid(self) -> bool:
        return math.isfinite(self.rho_e) and math.isfinite(self.z_eff) and self.rho_e > 0


def estimate(
    calibration: Calibration, lac: np.ndarray, lac_sem: np.ndarray | None = None
) -> Estimate:
    """(rho_e, Zeff) from a region's mean LACs (1/cm, (bins,)); ``lac_sem``: their standard errors.

    With ``lac_sem`` the fit weights each bin by 1/sem^2 and the uncertainties are the propagated
    standard errors (delta method for Zeff); without, bins weigh alike.
    """
    lac = np.asarray(lac, dtype=np.float64)
    if lac.shape != calibration.p.shape:
        raise ValueError(f"got {lac.size} bins of LAC but the calibration has {calibration.bins}")
    weights = None
    if lac_sem is not None:
        sem = np.maximum(
            np.asarray(lac_sem, dtype=np.float64), 1e-6 * max(float(np.abs(lac).mean()), 1e-12)
        )
        weights = 1.0 / sem**2
    a, b, cov = solve_ab(lac, calibration.p, calibration.c, weights)
    rho, z = rho_z_from_ab(np.asarray(a), np.asarray(b), calibration.n)
    rho_f, z_f = float(rho), float(z)
    model = a * calibration.p + b * calibration.c
    residual = float(np.sqrt(np.mean(((model - lac) / np.maximum(np.abs(lac), 1e-12)) ** 2)))
    if weights is None:
        # scale the unit-weight covariance by the residual variance (2 fitted parameters)
        dof = max(1, lac.size - 2)
        scale = np.maximum(np.abs(lac).mean(), 1e-12) ** 2
        sigma2 = float(np.sum((model - lac) ** 2)) / dof / scale
        cov = cov * sigma2
    m = calibration.n - 1.0
    if math.isfinite(z_f) and b > 0 and a > 0:
        # Zeff = (a/b)^(1/m): dZ/da = Z/(m a), dZ/db = -Z/(m b)
        grad = np.array([z_f / (m * a), -z_f / (m * b)])
        z_var = float(grad @ cov @ grad)
    else:
        z_var = float("nan")
    return Estimate(
        rho_e=rho_f,
        z_eff=z_f,
        rho_e_std=float(math.sqrt(max(float(cov[1, 1]), 0.0))),
        z_eff_std=float(math.sqrt(max(z_var, 0.0))) if math.isfinite(z_var) else float("nan"),
        residual=residual,
    )


def estimate_maps(
    calibration: Calibration, lac_images: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel rho_e and Zeff maps from (bins, ny, nx) LACs in 1/cm (NaN where unphysical)."""
    lac = np.moveaxis(np.asarray(lac_images, dtype=np.float64), 0, -1)
    a, b, _ = solve_ab(lac, calibration.p, calibration.c)
    rho, z = rho_z_from_ab(a, b, calibration.n)
    return rho.astype(np.float32), z.astype(np.float32)
