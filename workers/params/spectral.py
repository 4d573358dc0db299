"""Parameters and catalogue entries of the spectral jobs: ``spectral`` (classify) and ``spectral-calibrate`` (torch-free)."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from workers.params.base import AlgorithmEntry, AlgorithmParams, StrictParams

PIPELINE = "workers.pipelines.spectral:run"
VERSION = "1.2.0"  # 1.1.0: calibration warnings, regions flag an extrapolated Zeff; 1.2.0: abort
# when the scan's regularizer, lambda or pixel size differ from the calibration's
Regularizer = Literal["linf_vtv", "tnv", "tv", "sirt"]
LacEstimator = Literal["refit", "mean"]
Engine = Literal["auto", "fused", "generic"]

# lambda per regulariser when none is given: the best mean-correlation weights of our benchmark
# (benchmarks/bench_spectral.py, 7 projections, sigma = 0.05, line integrals of LACs per mm);
# the paper's values (30, 150, 16) belong to its own data scaling. SIRT ignores it.
DEFAULT_LAMBDA: dict[str, float] = {"linf_vtv": 0.3, "tnv": 10.0, "tv": 10.0, "sirt": 1.0}


class RegionOfInterest(BaseModel):
    """A circular region in volume pixels, the way experimenters mark rods."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    center: tuple[float, float] = Field(description="[row, col] in volume pixels")
    radius: Annotated[float, Field(gt=0.0, le=1e5)]


class ReferenceMaterial(BaseModel):
    """A reference rod of a calibration scan: known composition and density, where it lies."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Annotated[str, Field(min_length=1, max_length=200)]
    formula: Annotated[
        str,
        Field(
            min_length=1,
            max_length=500,
            description="formula ('(C5O2H8)n') or mass mixture ('0.5*H2O2 + 0.5*H2O')",
        ),
    ]
    density: Annotated[float, Field(gt=0.0, le=30.0, description="g/cm^3")]
    roi: RegionOfInterest

    @field_validator("formula")
    @classmethod
    def _known_elements(cls, formula: str) -> str:
        """Parse now (unknown elements, bad weights), not after the reconstruction."""
        from algorithms.spectral.materials import mass_fractions

        mass_fractions(formula)
        return formula


class AlarmBox(StrictParams):
    """A (rho_e, Zeff) box that alarms: around named library materials, or numeric ranges."""

    name: Annotated[str, Field(max_length=200)] | None = None
    materials: (
        Annotated[
            list[Annotated[str, Field(min_length=1, max_length=200)]],
            Field(min_length=1, max_length=200),
        ]
        | None
    ) = Field(None, description="library materials the box is drawn around")
    margin: Annotated[float, Field(ge=0.0, le=1.0)] = Field(
        0.02, description="relative margin around the materials' (rho_e, Zeff)"
    )
    rho_e: tuple[float, float] | None = Field(None, description="[low, high] mol e-/cm^3")
    z_eff: tuple[float, float] | None = Field(None, description="[low, high]")
    zeff_exponent: Annotated[float, Field(gt=0.0, le=20.0)] | None = Field(
        None, description="Zeff convention of numeric ranges (applied only when it matches)"
    )

    @model_validator(mode="after")
    def _materials_or_ranges(self) -> AlarmBox:
        if self.materials is None and (self.rho_e is None or self.z_eff is None):
            raise ValueError("a box needs 'materials' or both 'rho_e' and 'z_eff' ranges")
        for name, bounds in (("rho_e", self.rho_e), ("z_eff", self.z_eff)):
            if bounds is not None and not (math.isfinite(bounds[0]) and bounds[0] <= bounds[1]):
                raise ValueError(f"{name} must be [low, high] with low <= high")
        return self


class AlarmRules(StrictParams):
    """Alarm rules overriding the defaults field by field (``algorithms.spectral.library``)."""

    threat_categories: (
        Annotated[list[Annotated[str, Field(min_length=1, max_length=100)]], Field(max_length=50)]
        | None
    ) = Field(None, description="material categories that alarm (threat, simulant)")
    max_match_distance: Annotated[float, Field(gt=0.0, le=10.0)] | None = Field(
        None, description="relative (rho_e, Zeff) distance within which a region matches"
    )
    boxes: Annotated[list[AlarmBox], Field(max_length=100)] | None = None
    max_lac_per_cm: Annotated[float, Field(gt=0.0, le=1e4)] | None = Field(
        None, description="a region denser than this hides what lies behind it: abort"
    )
    min_region_pixels: Annotated[int, Field(ge=1, le=1_000_000)] | None = None


class _Reconstruction(AlgorithmParams):
    """Joint reconstruction settings shared by both spectral jobs (paper D eq. 5)."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    regularizer: Regularizer = Field("linf_vtv", description="L-inf VTV, TNV, channel TV or SIRT")
    lam: Annotated[float, Field(gt=0.0, le=1e9)] | None = Field(
        None, alias="lambda", description="data weight lambda of eq. 5 (default per regularizer)"
    )
    iterations: Annotated[int, Field(ge=1, le=10_000)] | None = Field(
        None, description="default: paper D Table 1 for the method and number of projections"
    )
    tol: Annotated[float, Field(ge=0.0, le=1.0)] = Field(
        2e-3, description="stop when both relative PDHG residuals fall below this"
    )

    def iterations_to_run(self, angles: int | None = None) -> int | None:
        """The iterations the reconstruction will take (Table 1 by default), for the service's
        limit; None when the default depends on an unknown view count."""
        if self.iterations is not None:
            return self.iterations
        if angles is None:
            return None
        from algorithms.spectral.iterations import default_iterations

        return default_iterations(self.regularizer, angles)

    erosion: Annotated[int, Field(ge=0, le=50)] = Field(
        2, description="pixels eroded from each region before averaging its LACs"
    )
    lac_estimator: LacEstimator = Field(
        "refit",
        description="region LACs: 'refit' (fitted to the sinograms on the region's shape) or "
        "'mean' (mean of the eroded region in the reconstruction)",
    )
    engine: Engine = Field(
        "auto",
        description="PDHG implementation: 'fused' CPU kernels, the 'generic' engine, or 'auto'",
    )
    row: Annotated[int, Field(ge=0)] | None = Field(
        None, description="detector row of 3D spectral data (default: the middle one)"
    )

    def lambda_value(self) -> float:
        return self.lam if self.lam is not None else DEFAULT_LAMBDA[self.regularizer]


class SpectralCalibrateParams(_Reconstruction):
    """Calibrate SIMCAD's p, c and n on a scan of reference materials; writes calibration.json."""

    references: Annotated[list[ReferenceMaterial], Field(min_length=3, max_length=200)]
    zeff_exponent: Annotated[float, Field(gt=0.0, le=20.0)] | Literal["self-consistent"] = Field(
        "self-consistent",
        description="exponent l of Zeff (eq. 27): 'self-consistent' (l = n - 1) or a number (8 = paper's tables)",
    )

    @field_validator("zeff_exponent", mode="before")
    @classmethod
    def _number_or_keyword(cls, value: Any) -> Any:
        """One clear error instead of one per branch of the union."""
        if isinstance(value, str) and value != "self-consistent":
            raise ValueError(f"must be a number in (0, 20] or 'self-consistent', not {value!r}")
        return value

    @model_validator(mode="after")
    def _distinct_references(self) -> SpectralCalibrateParams:
        """Two references with one name, or on one ROI, fit nonsense without saying so."""
        seen: dict[str, int] = {}
        rois: dict[tuple[float, float, float], str] = {}
        for k, ref in enumerate(self.references):
            if ref.name in seen:
                raise ValueError(
                    f"references.{k}.name: {ref.name!r} is also reference {seen[ref.name]}"
                )
            seen[ref.name] = k
            key = (float(ref.roi.center[0]), float(ref.roi.center[1]), float(ref.roi.radius))
            if key in rois:
                raise ValueError(
                    f"references.{k}.roi: the same ROI as reference {rois[key]!r}; each reference "
                    "needs its own object"
                )
            rois[key] = ref.name
        return self


class SpectralParams(_Reconstruction):
    """Reconstruct, segment and classify a bag slice; writes classification.json with the decision."""

    calibration: Annotated[
        str,
        Field(
            min_length=1,
            max_length=1000,
            description="calibration.json path (command line) or calibration id (service)",
        ),
    ]
    threshold: Annotated[float, Field(gt=0.0, le=100.0)] = Field(
        0.05, description="objects: bin-mean LAC above this (1/cm), then connected components"
    )
    min_region_pixels: Annotated[int, Field(ge=1, le=1_000_000)] | None = Field(
        None, description="smallest region classified (default: the rules' value, 20)"
    )
    materials: Annotated[list[dict[str, Any]], Field(max_length=500)] | None = Field(
        None, description="extra library materials {name, formula, density, category}"
    )
    library: Annotated[str, Field(max_length=1000)] | None = Field(
        None,
        description="JSON file {materials: [...], rules: {...}} extending the library (service: "
        "only under TOMOSEG_ALLOWED_ROOTS)",
    )
    rules: AlarmRules | None = Field(None, description="alarm rules overriding the defaults")
    maps: bool = Field(False, description="also write per-pixel rho_e and Zeff maps")

    @field_validator("materials")
    @classmethod
    def _valid_materials(cls, entries: list[dict[str, Any]] | None) -> list[dict[str, Any]] | None:
        """Unknown fields, formulas and densities are checked now, not after the reconstruction."""
        from algorithms.spectral.library import load_materials

        if entries is not None:
            load_materials(entries)
        return entries

    @field_validator("rules")
    @classmethod
    def _rules_name_known_things(
        cls, rules: AlarmRules | None, info: ValidationInfo
    ) -> AlarmRules | None:
        """Box materials and threat categories must exist (a misspelt one silently weakened the
        screening, or failed only after the reconstruction). With a ``library`` file the names
        it adds are only known at run time, so the check waits for the job then. (A field
        validator, so the error names ``params.rules``; ``materials`` and ``library`` are
        declared before ``rules`` and validated first.)"""
        if rules is None or info.data.get("library") is not None:
            return rules
        from algorithms.spectral.library import build_library

        materials, _ = build_library(info.data.get("materials"))
        names = {m.name for m in materials}
        categories = {m.category for m in materials}
        for k, box in enumerate(rules.boxes or []):
            unknown = [n for n in box.materials or [] if n not in names]
            if unknown:
                raise ValueError(
                    f"rules.boxes.{k}.materials: unknown material(s) {unknown}; known: "
                    f"{', '.join(sorted(names))}"
                )
        unknown_categories = sorted(set(rules.threat_categories or []) - categories)
        if unknown_categories:
            raise ValueError(
                f"rules.threat_categories: unknown categories {unknown_categories}; the library "
                f"has {sorted(categories)}"
            )
        return rules


# parallel3d data are reconstructed at one detector row (parameter ``row``); cone3d is not offered.
SPECTRAL_GEOMETRIES = ("parallel2d", "fan2d", "parallel3d")

ENTRIES = [
    AlgorithmEntry(
        name="spectral",
        version=VERSION,
        summary="Spectral CT: joint L-inf VTV reconstruction and SIMCAD material classification",
        params=SpectralParams,
        pipeline=PIPELINE,
        input_kind="spectral",
        geometry_types=SPECTRAL_GEOMETRIES,
    ),
    AlgorithmEntry(
        name="spectral-calibrate",
        version=VERSION,
        summary="Spectral CT: SIMCAD calibration on reference materials",
        params=SpectralCalibrateParams,
        pipeline=PIPELINE,
        input_kind="spectral",
        geometry_types=SPECTRAL_GEOMETRIES,
    ),
]
