"""Spectral phantoms: rods of library materials (optionally in a plastic container), exact line integrals per bin.

Rods are disks given in volume pixels (centre [row, col], radius), the way experimenters mark
them; each bin's sinogram is the sum of exact chord lengths times the rod's bin-averaged LAC
(no pixel grid involved, so no inverse crime). Noise: Gaussian with an absolute sigma on the
line integrals (the paper's sigma = 0.05 on all bins; large sigma on chosen bins for its §3.4),
or Poisson counts N0 exp(-p) per bin.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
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
        """Rod index + 1 per pixel centre (0 elsewhere), for tests and ground truth regions."""
        rows, cols = np.mgrid[0 : self.size, 0 : self.size]
        labels = np.zeros((self.size, self.size), dtype=np.int32)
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

    def sinograms(self, geometry: Parallel2D) -> np.ndarray:
        """Exact line integrals (bins, angles, detector) for a parallel2d geometry."""
        theta = geometry.angles_array()
        s = geometry.det_centers() - geometry.axis_u()
        out = np.zeros((len(self.edges_kev) - 1, len(theta), s.size))
        for lac, x, y, r in self._disks():
            offset = s[None, :] - (x * np.cos(theta)[:, None] + y * np.sin(theta)[:, None])
            chord = 2.0 * np.sqrt(np.clip(r * r - offset * offset, 0.0, None))
            out += lac[:, None, None] * chord[None]
        return out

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


def write_spectral_dataset(
    path: str | Path, sinograms: np.ndarray, geometry_json: dict[str, Any], edges_kev: np.ndarray
) -> Path:
    """Spectral Data Exchange file (contract §2): /exchange/data (bins, angles, 1, detector), energies."""
    import json

    import h5py

    path = Path(path)
    data = np.asarray(sinograms, dtype=np.float32)
    tmp = path.with_name(f".{path.name}.part")
    with h5py.File(tmp, "w") as h5:
        h5["/exchange/data"] = data[:, :, None, :]
        angles = geometry_json.get("angles_deg")
        if isinstance(angles, list):
            h5["/exchange/theta"] = np.asarray(angles, dtype=np.float64)
        h5["/exchange/energy_kev"] = bin_centers(edges_kev)
        h5["/exchange/energy_edges_kev"] = np.asarray(edges_kev, dtype=np.float64)
        h5["/tomoseg/geometry"] = json.dumps(geometry_json)
    tmp.replace(path)
    return path


def _demo(kind: str, size: int = 128) -> SpectralPhantom:
    radius = size * 18.0 / 256
    if kind == "calibration":
        return calibration_phantoms(size, radius)[0]
    if kind == "bag":
        names = ["Water 2", "POM-H", "Aluminum", "PET", "Ethanol 40%"]
        mats = [find_material(n) for n in names]
        return SpectralPhantom(
            rods=ring_layout(mats, size, radius, ring=0.25 * size),
            size=size,
            container=Container(find_material("PMMA"), 0.47 * size, 0.44 * size),
        )
    return test_phantoms(size, radius)[0]


# For ``tomoseg simulate``: name -> factory of a SpectralPhantom.
PHANTOMS = {
    "spectral-calibration": lambda: _demo("calibration"),
    "spectral-test": lambda: _demo("test"),
    "spectral-bag": lambda: _demo("bag"),
}
