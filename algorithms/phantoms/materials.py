"""Multi-material analytic phantoms in the spirit of the DALM paper's Fig. 8, and topology test objects.

All are 2D, defined in the normalised frame (inside the disk of radius 0.95) from disks, ellipses
and polygons, so exact line integrals exist for any ray (``LabelledPhantom.line_integrals``).
Attenuations are per normalised unit, chosen distinct per material so labels follow from values.

- ``two_materials``   body with inclusions and a hole (thesis Phantom 1: simple shapes)
- ``three_materials`` non-convex polygons and disks (Phantom 2)
- ``foam``            a walled foam with many small seeded holes (Phantom 3)
- ``six_materials``   six materials, some nested (Phantom 4)
- ``fine_features``   four materials with thin bars and tiny disks near the edge (Phantom 5)
- ``five_disks``, ``spiral``, ``ring``: objects for topology changes (split, a long thin
  non-convex band, a hole).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from algorithms.phantoms.labelled import (
    LabelledPhantom,
    PhantomBuilder,
    disk,
    ellipse,
    polygon,
)


def _regular_polygon(x: float, y: float, r: float, sides: int, turn_deg: float = 0.0) -> np.ndarray:
    t = np.deg2rad(turn_deg) + 2 * np.pi * np.arange(sides) / sides
    return np.column_stack([x + r * np.cos(t), y + r * np.sin(t)])


def _star(x: float, y: float, r_out: float, r_in: float, points: int, turn_deg: float = 90.0):
    t = np.deg2rad(turn_deg) + np.pi * np.arange(2 * points) / points
    r = np.where(np.arange(2 * points) % 2 == 0, r_out, r_in)
    return np.column_stack([x + r * np.cos(t), y + r * np.sin(t)])


def _rectangle(x: float, y: float, w: float, h: float, angle_deg: float = 0.0) -> np.ndarray:
    c, s = np.cos(np.deg2rad(angle_deg)), np.sin(np.deg2rad(angle_deg))
    corners = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2
    return corners @ np.array([[c, s], [-s, c]]) + [x, y]


def two_materials() -> LabelledPhantom:
    """Two materials: an elliptic body with dense inclusions (a disk, a square) and an air hole."""
    b = PhantomBuilder("two_materials", {"body": 0.5, "dense": 1.0})
    b.add(ellipse(0.0, 0.0, 0.85, 0.7), "body")
    b.add(disk(-0.4, 0.1, 0.2), "dense", on="body")
    b.add(polygon(_rectangle(0.35, -0.2, 0.3, 0.3, 20.0)), "dense", on="body")
    b.hole(ellipse(0.1, 0.38, 0.15, 0.08, -15.0), on="body")
    return b.build()


def three_materials() -> LabelledPhantom:
    """Three materials: a disk body holding a triangle, a five-pointed star and a small disk."""
    b = PhantomBuilder("three_materials", {"matrix": 0.3, "mid": 0.6, "dense": 1.0})
    b.add(disk(0.0, 0.0, 0.88), "matrix")
    b.add(polygon([(-0.65, -0.45), (-0.05, -0.55), (-0.35, 0.1)]), "mid", on="matrix")
    b.add(polygon(_star(0.3, 0.25, 0.38, 0.16, 5)), "dense", on="matrix")
    b.add(disk(0.35, -0.5, 0.12), "dense", on="matrix")
    b.add(disk(-0.35, 0.5, 0.1), "mid", on="matrix")
    return b.build()


def foam(seed: int = 0, holes: int = 150) -> LabelledPhantom:
    """A foam: a wall ring around a foam disk with ``holes`` non-overlapping air bubbles (seeded)."""
    rng = np.random.default_rng(seed)
    b = PhantomBuilder("foam", {"foam": 0.5, "wall": 1.0})
    b.add(disk(0.0, 0.0, 0.92), "wall")
    b.add(disk(0.0, 0.0, 0.84), "foam", on="wall")
    placed: list[tuple[float, float, float]] = []
    attempts = 0
    while len(placed) < holes and attempts < 200 * holes:
        attempts += 1
        r = float(rng.uniform(0.02, 0.08))
        x, y = (float(v) for v in rng.uniform(-0.82, 0.82, size=2))
        if np.hypot(x, y) + r > 0.82:  # keep a band of foam inside the wall
            continue
        if any(np.hypot(x - px, y - py) < r + pr + 0.012 for px, py, pr in placed):
            continue
        placed.append((x, y, r))
    for x, y, r in placed:
        b.hole(disk(x, y, r), on="foam")
    return b.build()


def six_materials() -> LabelledPhantom:
    """Six materials, including nested parts and a thin plate."""
    b = PhantomBuilder(
        "six_materials",
        {"m1": 0.2, "m2": 0.35, "m3": 0.5, "m4": 0.65, "m5": 0.8, "m6": 1.0},
    )
    b.add(ellipse(0.0, 0.0, 0.9, 0.8), "m1")
    b.add(disk(-0.45, 0.25, 0.25), "m2", on="m1")
    b.add(disk(-0.45, 0.25, 0.1), "m6", on="m2")
    b.add(ellipse(0.35, 0.35, 0.22, 0.12, 35.0), "m3", on="m1")
    b.add(polygon(_regular_polygon(0.3, -0.3, 0.22, 6)), "m4", on="m1")
    b.add(polygon([(-0.6, -0.35), (-0.15, -0.3), (-0.4, -0.62)]), "m5", on="m1")
    b.add(polygon(_rectangle(0.0, 0.62, 0.5, 0.04)), "m5", on="m1")
    b.add(disk(0.62, -0.05, 0.05), "m6", on="m1")
    return b.build()


def fine_features() -> LabelledPhantom:
    """Four materials; thin bars (width 0.02) and tiny disks (r 0.015-0.03) close to the edge."""
    b = PhantomBuilder("fine_features", {"body": 0.4, "insert": 0.6, "bar": 0.8, "speck": 1.2})
    b.add(disk(0.0, 0.0, 0.92), "body")
    b.add(ellipse(-0.1, 0.05, 0.4, 0.3, 10.0), "insert", on="body")
    b.hole(polygon(_rectangle(-0.1, 0.05, 0.5, 0.015, 10.0)), on="insert")  # a thin crack
    for k, angle in enumerate(np.linspace(0.0, 330.0, 12)):
        t = np.deg2rad(angle)
        r = 0.82
        if k % 2 == 0:  # radial bars pointing at the rim
            b.add(
                polygon(_rectangle(r * np.cos(t), r * np.sin(t), 0.12, 0.02, angle)),
                "bar",
                on="body",
            )
        else:  # tiny specks
            b.add(
                disk(0.84 * np.cos(t), 0.84 * np.sin(t), 0.015 + 0.003 * k / 2), "speck", on="body"
            )
    b.add(disk(0.45, -0.35, 0.03), "speck", on="body")
    return b.build()


def five_disks(distinct: bool = False) -> LabelledPhantom:
    """Five disjoint disks on a pentagon (one material, or five with ``distinct``)."""
    mats = {f"disk{k + 1}": 0.4 + 0.15 * k for k in range(5)} if distinct else {"disk": 1.0}
    b = PhantomBuilder("five_disks", mats)
    for k, (x, y) in enumerate(_regular_polygon(0.0, 0.0, 0.5, 5, 90.0)):
        b.add(disk(float(x), float(y), 0.2), f"disk{k + 1}" if distinct else "disk")
    return b.build()


def spiral(turns: float = 2.0, width: float = 0.1, samples_per_turn: int = 96) -> LabelledPhantom:
    """An Archimedean spiral band as one non-convex polygon (one material)."""
    if width <= 0 or turns <= 0:
        raise ValueError("spiral needs positive turns and width")
    t = np.linspace(0.0, 2 * np.pi * turns, int(samples_per_turn * turns) + 1)
    r0, r1 = 0.1 + width / 2, 0.85 - width / 2
    r = r0 + (r1 - r0) * t / t[-1]
    if (r1 - r0) / turns <= width:
        raise ValueError("spiral turns overlap: lower turns or width")
    outer = np.column_stack([(r + width / 2) * np.cos(t), (r + width / 2) * np.sin(t)])
    inner = np.column_stack([(r - width / 2) * np.cos(t), (r - width / 2) * np.sin(t)])
    b = PhantomBuilder("spiral", {"spiral": 1.0})
    b.add(polygon(np.concatenate([outer, inner[::-1]])), "spiral")
    return b.build()


def ring(outer: float = 0.7, inner: float = 0.45) -> LabelledPhantom:
    """An annulus (one material with a hole in the middle)."""
    if not 0 < inner < outer < 0.95:
        raise ValueError("ring needs 0 < inner < outer < 0.95")
    b = PhantomBuilder("ring", {"ring": 1.0})
    b.add(disk(0.0, 0.0, outer), "ring")
    b.hole(disk(0.0, 0.0, inner), on="ring")
    return b.build()


MATERIAL_PHANTOMS: dict[str, Callable[[], LabelledPhantom]] = {
    "two_materials": two_materials,
    "three_materials": three_materials,
    "foam": foam,
    "six_materials": six_materials,
    "fine_features": fine_features,
}

TOPOLOGY_PHANTOMS: dict[str, Callable[[], LabelledPhantom]] = {
    "five_disks": five_disks,
    "spiral": spiral,
    "ring": ring,
}


def material_phantoms() -> dict[str, LabelledPhantom]:
    """The five labelled multi-material phantoms (Fig. 8 of the DALM paper in spirit), by name."""
    return {name: make() for name, make in MATERIAL_PHANTOMS.items()}
