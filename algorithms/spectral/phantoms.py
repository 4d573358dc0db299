"""Spectral phantoms: rods of library materials (optionally in a plastic container), exact line integrals per bin.

Rods are disks given in volume pixels (centre [row, col], radius), the way experimenters mark
them; each bin's sinogram is the sum of exact chord lengths times the rod's bin-averaged LAC
(no pixel grid involved, so no inverse crime). Noise: Gaussian with an absolute sigma on the
line integrals (the paper's sigma = 0.05 on all bins; large sigma on chosen bins for its §3.4),
or Poisson counts N0 exp(-p) per bin.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from algorithms.geometry import Parallel2D, VolumeGrid
from algorithms.spectral.library import CALIBRATION_MATERIALS, TEST_MATERIALS, find_material
from algorithms.spectral.materials import PAPER_BIN_EDGES_KEV, Material, bin_centers, per_cm_factor


@dataclass(frozen=True)
class Rod:
    """A disk of ``material``: centre (row, col) and radius in volume pixels."""

    material: Material
    center: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class Container:
    """A plastic ring (outer and inner radius in pixels) centred on the grid."""

    material: Material
    outer_radius: float
    inner_radius: float


@dataclass(frozen=True)
class SpectralPhantom:
    """Rods (and an optional container) on a square grid of ``size`` pixels of ``voxel_size`` units."""

    rods: tuple[Rod, ...]
    size: int = 256
    voxel_size: float = 0.5
    units: str = "mm"
    container: Container | None = None
    edges_kev: np.ndarray = field(default_factory=lambda: PAPER_BIN_EDGES_KEV.copy())

    def grid(self) -> VolumeGrid:
        return VolumeGrid(
            shape=(self.size, self.size), voxel_size=(self.voxel_size, self.voxel_size)
        )

    def _disks(self) -> list[tuple[np.ndarray, float, float, float]]:
        """(lac per unit per bin, centre x, centre y, radius in units) of every additive disk."""
        grid = self.grid()
        factor = per_cm_factor(self.units)
        half = (self.size - 1) / 2.0
        disks = []
        for rod in self.rods:
            lac = rod.material.lac(self.edges_kev) / factor
            x = (rod.center[1] - half) * grid.voxel_size[1]
            y = -(rod.center[0] - half) * grid.voxel_size[0]
            disks.append((lac, x, y, rod.radius * self.voxel_size))
        if self.container is not None:
            lac = self.container.material.lac(self.edges_kev) / factor
            disks.append((lac, 0.0, 0.0, self.container.outer_radius * self.voxel_size))
            disks.append((-lac, 0.0, 0.0, self.container.inner_radius * self.voxel_size))
        return disks

    def labels(self) -> np.ndarray:
        """Rod index + 1 per pixel centre, the container wall (if any) len(rods) + 1, 0 elsewhere:
        the ground-truth regions, consistent with ``image`` (nothing with attenuation is 0)."""
        rows, cols = np.mgrid[0 : self.size, 0 : self.size]
        labels = np.zeros((self.size, self.size), dtype=np.int32)
        if self.container is not None:
            half = (self.size - 1) / 2.0
            r2 = (rows - half) ** 2 + (cols - half) ** 2
            wall = (r2 <= self.container.outer_radius**2) & (r2 > self.container.inner_radius**2)
            labels[wall] = len(self.rods) + 1
        for k, rod in enumerate(self.rods, start=1):
            inside = (rows - rod.center[0]) ** 2 + (cols - rod.center[1]) ** 2 <= rod.radius**2
            labels[inside] = k
        return labels

    def image(self, supersample: int = 4) -> np.ndarray:
        """Ground-truth LAC images (bins, ny, nx) per unit length, pixel averages by supersampling."""
        n, s = self.size, supersample
        sub = (np.arange(n * s) + 0.5) / s - 0.5
        half = (n - 1) / 2.0
        xs = (sub - half) * self.voxel_size
        ys = -(sub - half) * self.voxel_size
        xx, yy = np.meshgrid(xs, ys)
        disks = self._disks()
        out = np.zeros((len(self.edges_kev) - 1, n, n))
        for lac, x, y, r in disks:
            inside = ((xx - x) ** 2 + (yy - y) ** 2 <= r * r).reshape(n, s, n, s).mean(axis=(1, 3))
            out += lac[:, None, None] * inside[None]
        return out.astype(np.float32)

    def line_integrals(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Exact integrals (bins, *rays) along 2D rays (origins, unit directions (..., 2))."""
        out = np.zeros((len(self.edges_kev) - 1, *origins.shape[:-1]))
        for lac, x, y, r in self._disks():
            # distance from the disk centre to each ray: |(c - o) x d|
            dist = (x - origins[..., 0]) * directions[..., 1] - (y - origins[..., 1]) * directions[
                ..., 0
            ]
            chord = 2.0 * np.sqrt(np.clip(r * r - dist * dist, 0.0, None))
            out += lac.reshape(-1, *([1] * chord.ndim)) * chord[None]
        return out

    def sinograms(self, geometry: Any) -> np.ndarray:
        """Exact line integrals (bins, *geometry.data_shape) for any 2D geometry."""
        from algorithms.rays import ray_bundle

        if geometry.ndim != 2:
            raise ValueError(f"spectral phantoms are 2D; got a {geometry.type} geometry")
        origins, directions = ray_bundle(geometry)
        return self.line_integrals(origins, directions)

    def geometry(self, num_angles: int, detector: int | None = None) -> Parallel2D:
        """Equally spaced parallel-beam angles over [0, pi), one detector pixel per voxel."""
        angles = tuple(np.arange(num_angles) * np.pi / num_angles)
        return Parallel2D(
            angles=angles,
            volume=self.grid(),
            det_count=detector or self.size,
            det_spacing=self.voxel_size,
            units=self.units,
        )


def add_noise(
    sinograms: np.ndarray,
    *,
    sigma: float = 0.0,
    bin_sigma: dict[int, float] | None = None,
    photons: float | None = None,
    seed: int = 0,
) -> np.ndarray:
    """Noisy copy of line integrals (bins, ...).

    ``sigma``: absolute Gaussian sigma on every bin's line integrals (paper D §3.6 uses 0.05);
    ``bin_sigma``: extra absolute sigma on chosen bins (its §3.4: 0.5-1.5 on 48.7 and 101.6 keV);
    ``photons``: Poisson counts I ~ Poisson(N0 exp(-p)) per bin, then p = -log(max(I, 1)/N0).
    """
    rng = np.random.default_rng(seed)
    out = np.asarray(sinograms, dtype=np.float64).copy()
    if photons is not None:
        if not photons > 0:
            raise ValueError(f"photons must be positive, got {photons!r}")
        counts = rng.poisson(photons * np.exp(-out))
        out = -np.log(np.maximum(counts, 1) / photons)
    if sigma > 0:
        out += rng.normal(0.0, sigma, out.shape)
    for b, s in (bin_sigma or {}).items():
        out[b] += rng.normal(0.0, s, out[b].shape)
    return out


def ring_layout(
    materials: list[Material], size: int = 256, rod_radius: float = 18.0, ring: float | None = None
) -> tuple[Rod, ...]:
    """Rods evenly placed on a circle around the centre (one in the centre when there are 6+)."""
    half = (size - 1) / 2.0
    ring = 0.3 * size if ring is None else ring
    rods = []
    around = materials if len(materials) < 6 else materials[1:]
    if len(materials) >= 6:
        rods.append(Rod(materials[0], (half, half), rod_radius))
    for k, m in enumerate(around):
        angle = 2 * np.pi * k / len(around)
        rods.append(Rod(m, (half - ring * np.cos(angle), half + ring * np.sin(angle)), rod_radius))
    return tuple(rods)


def material_groups(names: list[str], per_phantom: int = 5) -> list[list[Material]]:
    """Library materials by name, in groups of ``per_phantom`` (one scan each)."""
    mats = [find_material(n) for n in names]
    return [mats[i : i + per_phantom] for i in range(0, len(mats), per_phantom)]


def calibration_phantoms(size: int = 256, rod_radius: float = 18.0) -> list[SpectralPhantom]:
    """The Table 2 materials as scans of five rods each (the paper scanned them in batches too)."""
    groups = material_groups([m["name"] for m in CALIBRATION_MATERIALS])
    return [SpectralPhantom(rods=ring_layout(g, size, rod_radius), size=size) for g in groups]


def test_phantoms(size: int = 256, rod_radius: float = 18.0) -> list[SpectralPhantom]:
    """The Table 3 materials (held out from calibration), five rods per scan."""
    groups = material_groups([m["name"] for m in TEST_MATERIALS])
    return [SpectralPhantom(rods=ring_layout(g, size, rod_radius), size=size) for g in groups]


def rod_references(phantom: SpectralPhantom) -> list[dict[str, Any]]:
    """The ``references`` parameter of a spectral-calibrate job for this phantom's rods."""
    return [
        {
            "name": rod.material.name,
            "formula": rod.material.composition,
            "density": rod.material.density,
            "roi": {
                "center": [float(rod.center[0]), float(rod.center[1])],
                "radius": float(rod.radius),
            },
        }
        for rod in phantom.rods
    ]


def _on_grid(kind: str, grid: VolumeGrid, units: str, group: int) -> SpectralPhantom:
    """A demo phantom scaled to a square 2D grid (rod radius 7 % of the width)."""
    if grid.ndim != 2 or grid.shape[0] != grid.shape[1]:
        raise ValueError(f"spectral phantoms need a square 2D volume, got shape {grid.shape}")
    size = grid.shape[0]
    radius = size * 18.0 / 256
    if kind == "calibration":
        phantoms = calibration_phantoms(size, radius)
    elif kind == "test":
        phantoms = test_phantoms(size, radius)
    else:
        names = ["Water 2", "POM-H", "Aluminum", "PET", "Hyd. Peroxide"]
        mats = [find_material(n) for n in names]
        phantoms = [
            SpectralPhantom(
                rods=ring_layout(mats, size, radius, ring=0.25 * size),
                size=size,
                container=Container(find_material("PMMA"), 0.47 * size, 0.44 * size),
            )
        ]
    if not 0 <= group < len(phantoms):
        raise ValueError(f"{kind} phantom group {group} outside 0..{len(phantoms) - 1}")
    ph = phantoms[group]
    return SpectralPhantom(
        rods=ph.rods, size=size, voxel_size=grid.voxel_size[0], units=units, container=ph.container
    )


def _provider(kind: str):  # noqa: ANN202 - returns the simulate provider
    def provide(request: Any) -> Any:
        from algorithms.simulate import SimulatedData

        geometry = request.geometry
        group = int(request.options.get("group", 0))
        ph = _on_grid(kind, geometry.volume, geometry.units, group)
        clean = ph.sinograms(geometry).astype(np.float32)
        labels = ph.labels().astype(np.uint8)
        materials = [rod.material for rod in ph.rods]
        if ph.container is not None:
            materials.append(ph.container.material)
        attenuations = np.stack(
            [np.zeros(len(ph.edges_kev) - 1)]
            + [m.lac(ph.edges_kev) / per_cm_factor(ph.units) for m in materials]
        ).astype(np.float32)
        return SimulatedData(
            geometry=geometry,
            clean=clean,
            volume=ph.image(request.supersample),
            labels=labels,
            attenuations=attenuations,
            materials=("air", *(m.name for m in materials)),
            energies_kev=bin_centers(ph.edges_kev),
            meta={
                "energy_edges_kev": [float(e) for e in ph.edges_kev],
                "references": rod_references(ph),
                "group": group,
            },
        )

    return provide


# For ``tomoseg simulate`` (algorithms.simulate providers): the Table 2 rods in groups of five
# (option ``group`` 0-3), the Table 3 rods (groups 0-2), and a PMMA "bag" with a threat inside.
PHANTOMS = {
    "spectral-calibration": _provider("calibration"),
    "spectral-test": _provider("test"),
    "spectral-bag": _provider("bag"),
}
