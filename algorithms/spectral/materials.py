"""Materials from formula and density: electron density, effective atomic number and bin-averaged LACs.

rho_e (paper D eq. 26) = rho * sum(w_i Z_i / A_i) in mol e-/cm^3; Zeff (eq. 27 with exponent l) =
(sum_i r_i Z_i^l)^(1/l), r_i the electron fractions. LACs come from xraydb's elemental mass
attenuation (photo + Compton + Rayleigh: Rayleigh changes the low bins by ~11-13 %, so it is
included everywhere, consistently) averaged over each energy bin with a flat in-bin spectrum.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache

import numpy as np

# 15 equal bins between the paper's thresholds 33.2 and 132.4 keV (paper D §1, width 6.613 keV).
PAPER_BIN_EDGES_KEV = np.linspace(33.2, 132.4, 16)

_TOKEN = re.compile(r"([A-Z][a-z]?)(\d*\.?\d*)|(\()|(\))(\d*\.?\d*)")


def parse_formula(formula: str) -> dict[str, float]:
    """Atom counts of a chemical formula such as ``"(C5O2H8)n"`` or ``"CH3OH"`` (polymer ``n`` ignored)."""
    text = formula.strip()
    if text.endswith("n") and text.startswith("("):
        text = text[:-1]
    stack: list[dict[str, float]] = [{}]
    pos = 0
    while pos < len(text):
        match = _TOKEN.match(text, pos)
        if match is None:
            raise ValueError(f"cannot parse formula {formula!r} at {text[pos:]!r}")
        element, count, opening, closing, group_count = match.groups()
        if element:
            _check_element(element, formula)
            stack[-1][element] = stack[-1].get(element, 0.0) + float(count or 1)
        elif opening:
            stack.append({})
        elif closing:
            if len(stack) == 1:
                raise ValueError(f"unbalanced ')' in formula {formula!r}")
            group = stack.pop()
            factor = float(group_count or 1)
            for el, n in group.items():
                stack[-1][el] = stack[-1].get(el, 0.0) + n * factor
        pos = match.end()
    if len(stack) != 1:
        raise ValueError(f"unbalanced '(' in formula {formula!r}")
    if not stack[0]:
        raise ValueError(f"formula {formula!r} names no element")
    return stack[0]


@cache
def _element_table() -> dict[str, tuple[int, float]]:
    import xraydb

    table = {}
    for z in range(1, 99):
        symbol = xraydb.atomic_symbol(z)
        table[symbol] = (z, float(xraydb.atomic_mass(symbol)))
    return table


def _check_element(symbol: str, formula: str) -> None:
    if symbol not in _element_table():
        raise ValueError(f"unknown element {symbol!r} in formula {formula!r}")


def mass_fractions(composition: str) -> dict[str, float]:
    """Element mass fractions of a composition.

    A composition is a formula (``"H2O"``) or a mass-weighted mixture of formulas written
    ``"0.96*C2H6O + 0.04*H2O"`` (weights are normalised to sum to one).
    """
    table = _element_table()
    parts = [p.strip() for p in composition.split("+") if p.strip()]
    if not parts:
        raise ValueError(f"empty composition {composition!r}")
    total: dict[str, float] = {}
    weight_sum = 0.0
    for part in parts:
        weight, formula = 1.0, part
        if "*" in part:
            w_text, formula = (s.strip() for s in part.split("*", 1))
            try:
                weight = float(w_text)
            except ValueError as exc:
                raise ValueError(f"bad mixture weight {w_text!r} in {composition!r}") from exc
            if not weight > 0:
                raise ValueError(f"mixture weights must be positive in {composition!r}")
        atoms = parse_formula(formula)
        mass = sum(n * table[el][1] for el, n in atoms.items())
        for el, n in atoms.items():
            total[el] = total.get(el, 0.0) + weight * n * table[el][1] / mass
        weight_sum += weight
    return {el: w / weight_sum for el, w in total.items()}


def electron_density(composition: str, density: float) -> float:
    """rho_e = rho * sum_i w_i Z_i / A_i in mol e-/cm^3 (paper D eq. 26); density in g/cm^3."""
    if not density > 0:
        raise ValueError(f"density must be positive, got {density!r}")
    table = _element_table()
    return float(
        density
        * sum(w * table[el][0] / table[el][1] for el, w in mass_fractions(composition).items())
    )


def effective_atomic_number(composition: str, exponent: float) -> float:
    """Zeff = (sum_i r_i Z_i^l)^(1/l), r_i the electron fraction of element i (paper D eq. 27)."""
    if not exponent > 0:
        raise ValueError(f"the Zeff exponent must be positive, got {exponent!r}")
    table = _element_table()
    fractions = mass_fractions(composition)
    electrons = {el: w * table[el][0] / table[el][1] for el, w in fractions.items()}
    total = sum(electrons.values())
    return float(
        sum(e / total * table[el][0] ** exponent for el, e in electrons.items()) ** (1.0 / exponent)
    )


def bin_centers(edges_kev: np.ndarray) -> np.ndarray:
    """Centres of energy bins from their (bins + 1,) edges."""
    edges = np.asarray(edges_kev, dtype=np.float64)
    return 0.5 * (edges[1:] + edges[:-1])


def bin_edges_from_centers(centers_kev: np.ndarray) -> np.ndarray:
    """Edges halfway between centres (outer edges mirrored): for datasets that store centres only."""
    c = np.asarray(centers_kev, dtype=np.float64)
    if c.size == 1:
        return np.array([c[0] - 0.5, c[0] + 0.5])
    mid = 0.5 * (c[1:] + c[:-1])
    return np.concatenate([[c[0] - (mid[0] - c[0])], mid, [c[-1] + (c[-1] - mid[-1])]])


def lac_per_bin(
    composition: str, density: float, edges_kev: np.ndarray, samples_per_bin: int = 16
) -> np.ndarray:
    """Mean linear attenuation coefficient (1/cm) over each energy bin, shape (bins,).

    A flat spectrum inside each bin (midpoint rule with ``samples_per_bin`` energies).
    """
    import xraydb

    edges = np.asarray(edges_kev, dtype=np.float64)
    if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError("energy edges must be an increasing 1-D array of at least two values")
    fractions = mass_fractions(composition)
    offsets = (np.arange(samples_per_bin) + 0.5) / samples_per_bin
    energies_kev = edges[:-1, None] + np.diff(edges)[:, None] * offsets[None, :]
    mass_mu = np.zeros_like(energies_kev)
    for element, weight in fractions.items():
        mass_mu += weight * np.asarray(
            xraydb.mu_elam(element, energies_kev.ravel() * 1e3, kind="total")
        ).reshape(energies_kev.shape)
    return density * mass_mu.mean(axis=1)


@dataclass(frozen=True)
class Material:
    """A library material: composition and density, with the paper's tabulated values (l = 8) if any."""

    name: str
    composition: str
    density: float
    table_rho_e: float | None = None
    table_z_eff: float | None = None
    threat: bool = False
    category: str = "benign"

    def rho_e(self) -> float:
        return electron_density(self.composition, self.density)

    def z_eff(self, exponent: float) -> float:
        return effective_atomic_number(self.composition, exponent)

    def lac(self, edges_kev: np.ndarray) -> np.ndarray:
        return lac_per_bin(self.composition, self.density, edges_kev)


# Unit conversions of reconstructed attenuation (per geometry unit) to 1/cm.
PER_UNIT_TO_PER_CM = {"cm": 1.0, "mm": 10.0, "m": 0.01, "um": 1.0e4, "µm": 1.0e4}


def per_cm_factor(units: str) -> float:
    """Factor turning an attenuation per ``units`` into one per cm."""
    if units not in PER_UNIT_TO_PER_CM:
        raise ValueError(f"unknown length unit {units!r}; known: {', '.join(PER_UNIT_TO_PER_CM)}")
    return PER_UNIT_TO_PER_CM[units]
