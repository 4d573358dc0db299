"""The material library (paper D Tables 2 and 3) and the default alarm rules, as data.

Each entry: name, composition (formula or mass-weighted mixture ``"0.35*H4N2 + 0.65*H2O"``),
density (g/cm^3), the paper's tabulated rho_e and Zeff (exponent l = 8), a threat flag and a
category. Extend it with a ``materials`` parameter (list of such dicts) or a JSON file holding
``{"materials": [...], "rules": {...}}``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from algorithms.spectral.materials import Material

# Table 2 of paper D: the calibration set (mixtures are by mass, balance water; densities as tabulated).
CALIBRATION_MATERIALS: list[dict[str, Any]] = [
    {"name": "Graphite", "composition": "C", "density": 1.8, "rho_e": 0.899, "z_eff": 6.0},
    {"name": "PC", "composition": "(CO3C13H8)n", "density": 1.18, "rho_e": 0.610, "z_eff": 6.82},
    {"name": "PMMA", "composition": "(C5O2H8)n", "density": 1.18, "rho_e": 0.636, "z_eff": 7.02},
    {
        "name": "POM-C",
        "composition": "(CH2O)n",
        "density": 1.41,
        "rho_e": 0.753,
        "z_eff": 7.40,
        "category": "simulant",
    },
    {"name": "PTFE", "composition": "(C2F4)n", "density": 2.16, "rho_e": 1.035, "z_eff": 8.70},
    {
        "name": "N,N-Dimethylhydrazine",
        "composition": "C2H8N2",
        "density": 0.791,
        "rho_e": 0.447,
        "z_eff": 6.44,
        "category": "threat",
    },
    {
        "name": "Ethylenediamine",
        "composition": "C2H8N2",
        "density": 0.90,
        "rho_e": 0.509,
        "z_eff": 6.44,
    },
    {"name": "Acetone 2", "composition": "C3H6O", "density": 0.785, "rho_e": 0.432, "z_eff": 6.90},
    {
        "name": "Nitrobenzene",
        "composition": "C6H5NO2",
        "density": 1.20,
        "rho_e": 0.624,
        "z_eff": 7.00,
    },
    {
        "name": "Ethanol 96%",
        "composition": "0.96*C2H6O + 0.04*H2O",
        "density": 0.798,
        "rho_e": 0.450,
        "z_eff": 7.06,
    },
    {"name": "Methanol", "composition": "CH3OH", "density": 0.792, "rho_e": 0.446, "z_eff": 7.29},
    {
        "name": "Hydrazine solution",
        "composition": "0.35*H4N2 + 0.65*H2O",
        "density": 1.0,
        "rho_e": 0.561,
        "z_eff": 7.43,
        "category": "threat",
    },
    {
        "name": "Nitromethane",
        "composition": "CH3NO2",
        "density": 1.14,
        "rho_e": 0.597,
        "z_eff": 7.50,
        "category": "threat",
    },
    {"name": "Water", "composition": "H2O", "density": 0.997, "rho_e": 0.554, "z_eff": 7.78},
    {"name": "Water 3", "composition": "H2O", "density": 0.997, "rho_e": 0.554, "z_eff": 7.78},
    {
        "name": "Hyd. Peroxide 2",
        "composition": "0.5*H2O2 + 0.5*H2O",
        "density": 1.22,
        "rho_e": 0.661,
        "z_eff": 7.83,
        "category": "threat",
    },
    {"name": "Magnesium 2", "composition": "Mg", "density": 1.74, "rho_e": 0.859, "z_eff": 12.0},
    {"name": "Aluminum 2", "composition": "Al", "density": 2.70, "rho_e": 1.3, "z_eff": 13.0},
    {"name": "Aluminum 3", "composition": "Al", "density": 2.70, "rho_e": 1.3, "z_eff": 13.0},
    {"name": "Silicon", "composition": "Si", "density": 2.33, "rho_e": 1.161, "z_eff": 14.0},
]

# Table 3 of paper D: the held-out set classified after calibration.
TEST_MATERIALS: list[dict[str, Any]] = [
    {"name": "PET", "composition": "(C10H8O4)n", "density": 1.39, "rho_e": 0.721, "z_eff": 7.09},
    {
        "name": "POM-H",
        "composition": "(CH2O)n",
        "density": 1.43,
        "rho_e": 0.763,
        "z_eff": 7.40,
        "category": "simulant",
    },
    {"name": "PVDF", "composition": "(C2H2F2)n", "density": 1.79, "rho_e": 0.896, "z_eff": 8.40},
    {"name": "PTFE 2", "composition": "(C2F4)n", "density": 2.2, "rho_e": 1.056, "z_eff": 8.70},
    {"name": "2-Butanone", "composition": "C4H8O", "density": 0.805, "rho_e": 0.447, "z_eff": 6.76},
    {"name": "Acetone", "composition": "C3H6O", "density": 0.785, "rho_e": 0.432, "z_eff": 6.90},
    {"name": "Methanol 2", "composition": "CH3OH", "density": 0.792, "rho_e": 0.446, "z_eff": 7.29},
    {
        "name": "Ethanol 40%",
        "composition": "0.40*C2H6O + 0.60*H2O",
        "density": 0.947,
        "rho_e": 0.532,
        "z_eff": 7.63,
    },
    {"name": "Water 2", "composition": "H2O", "density": 0.997, "rho_e": 0.554, "z_eff": 7.78},
    {
        "name": "Nitric acid",
        "composition": "0.65*HNO3 + 0.35*H2O",
        "density": 1.39,
        "rho_e": 0.714,
        "z_eff": 7.80,
        "category": "threat",
    },
    {
        "name": "Hyd. Peroxide",
        "composition": "0.5*H2O2 + 0.5*H2O",
        "density": 1.22,
        "rho_e": 0.661,
        "z_eff": 7.83,
        "category": "threat",
    },
    {"name": "Magnesium", "composition": "Mg", "density": 1.74, "rho_e": 0.859, "z_eff": 12.0},
    {"name": "Aluminum", "composition": "Al", "density": 2.70, "rho_e": 1.3, "z_eff": 13.0},
    {"name": "Silicon powder", "composition": "Si", "density": 0.65, "rho_e": 0.324, "z_eff": 14.0},
    {"name": "Silicon 2", "composition": "Si", "density": 2.33, "rho_e": 1.161, "z_eff": 14.0},
]

# Alarm rules. ``threat_categories``: a region whose nearest material (within
# ``max_match_distance``, relative distance in (rho_e, Zeff)) has one of these categories alarms.
# ``boxes``: (rho_e, Zeff) boxes that alarm; a box is either numeric (``rho_e``/``z_eff`` ranges on
# the convention ``zeff_exponent``, applied only when the calibration uses the same exponent) or
# built around named library materials (``materials`` + relative ``margin``), which works on any
# convention. ``max_lac_per_cm``: a region denser than this hides what is behind it (abort).
DEFAULT_RULES: dict[str, Any] = {
    "threat_categories": ["threat", "simulant"],
    "max_match_distance": 0.05,
    "boxes": [
        {"name": "oxidiser liquids", "materials": ["Hyd. Peroxide", "Nitric acid"], "margin": 0.02},
    ],
    "max_lac_per_cm": 20.0,
    "min_region_pixels": 20,
}


def _material_from_dict(entry: dict[str, Any]) -> Material:
    unknown = set(entry) - {
        "name",
        "composition",
        "formula",
        "density",
        "rho_e",
        "z_eff",
        "threat",
        "category",
    }
    if unknown:
        raise ValueError(f"material entry has unknown fields {sorted(unknown)}")
    for key in ("name", "density"):
        if key not in entry:
            raise ValueError(f"material entry {entry!r} lacks {key!r}")
    composition = entry.get("composition", entry.get("formula"))
    if not composition:
        raise ValueError(f"material {entry['name']!r} lacks a composition/formula")
    category = str(entry.get("category", "threat" if entry.get("threat") else "benign"))
    material = Material(
        name=str(entry["name"]),
        composition=str(composition),
        density=float(entry["density"]),
        table_rho_e=entry.get("rho_e"),
        table_z_eff=entry.get("z_eff"),
        threat=bool(entry.get("threat", category in ("threat", "simulant"))),
        category=category,
    )
    material.rho_e()  # validates the formula and density now, with a message naming the material
    return material


def load_materials(entries: list[dict[str, Any]]) -> list[Material]:
    """Materials from dicts (``name``, ``composition`` or ``formula``, ``density``, optional fields)."""
    materials = []
    for entry in entries:
        try:
            materials.append(_material_from_dict(entry))
        except ValueError as exc:
            raise ValueError(f"material {entry.get('name', entry)!r}: {exc}") from exc
    return materials


def default_library() -> list[Material]:
    """Tables 2 and 3 of paper D (duplicates by composition and density are kept: names differ)."""
    return load_materials(CALIBRATION_MATERIALS + TEST_MATERIALS)


def find_material(name: str, library: list[Material] | None = None) -> Material:
    """The library material called ``name``; ValueError listing the known names otherwise."""
    materials = default_library() if library is None else library
    for material in materials:
        if material.name == name:
            return material
    raise ValueError(f"unknown material {name!r}; known: {', '.join(m.name for m in materials)}")


def build_library(
    extra: list[dict[str, Any]] | None = None, path: str | Path | None = None
) -> tuple[list[Material], dict[str, Any]]:
    """The default library and rules, extended by ``extra`` materials and a JSON file (same names replace)."""
    materials = {m.name: m for m in default_library()}
    rules = json.loads(json.dumps(DEFAULT_RULES))
    if path is not None:
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read material library {path}: {exc}") from exc
        if not isinstance(doc, dict):
            raise ValueError(f"material library {path} must hold a JSON object")
        for m in load_materials(doc.get("materials", [])):
            materials[m.name] = m
        rules.update(doc.get("rules", {}))
    for m in load_materials(extra or []):
        materials[m.name] = m
    return list(materials.values()), rules
