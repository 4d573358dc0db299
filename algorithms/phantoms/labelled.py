"""Labelled analytic phantoms: additive shapes (exact line integrals) plus materials with known attenuations.

A ``LabelledPhantom`` is a sequence of additive analytic shapes (``algorithms.phantoms.analytic``)
and a table of material attenuations, one per label (label 0 is the background, attenuation 0).
The label of a point is the material whose attenuation equals the phantom's value there; points
inside no shape are background. So the label map, the attenuation image and the line integrals
all come from the same shapes and can never disagree.

Phantoms are defined in a normalised frame (the object fits the unit disk / ball) with attenuations
per normalised unit. ``scaled(s)`` is a change of length unit: coordinates times s, attenuations
divided by s, so line integrals (and hence the data) do not change; ``fitted_to(grid)`` places
the phantom on a volume grid (unit disk -> half the grid's smaller in-plane extent).

Build phantoms with ``PhantomBuilder``: paint regions in order, each on top of a material it lies
inside, and the builder derives the additive value increments.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from algorithms.geometry import VolumeGrid
from algorithms.phantoms.analytic import (
    Ellipse,
    Ellipsoid,
    Polygon,
    Shape,
    line_integrals,
    rasterize,
)

LEVEL_TOLERANCE = 1e-4  # relative to the largest attenuation: float32 sums stay far below it


def scale_shape(shape: Shape, factor: float) -> Shape:
    """The same shape with lengths multiplied by ``factor`` and its value divided by it."""
    if isinstance(shape, Polygon):
        verts = tuple((x * factor, y * factor) for x, y in shape.vertices)
        return Polygon(vertices=verts, value=shape.value / factor)
    center = tuple(c * factor for c in shape.center)
    axes = tuple(a * factor for a in shape.axes)
    return replace(shape, center=center, axes=axes, value=shape.value / factor)  # type: ignore[arg-type]


def in_plane_radius(grid: VolumeGrid) -> float:
    """Half the smaller in-plane (x, y) extent of ``grid``: where the unit disk is mapped."""
    ny, nx = grid.shape[-2:]
    vy, vx = grid.voxel_size[-2:]
    return 0.5 * min(ny * vy, nx * vx)


@dataclass(frozen=True)
class LabelledPhantom:
    """Analytic phantom with materials.

    ``shapes``: additive analytic shapes (values sum where they overlap).
    ``attenuations``: attenuation per label, ``attenuations[0] == 0`` (background); every
    value the shapes produce inside the object must be one of them (checked when labelling).
    ``materials``: a name per label (``materials[0] == "background"``).
    """

    name: str
    shapes: tuple[Shape, ...]
    attenuations: tuple[float, ...]
    materials: tuple[str, ...]

    def __post_init__(self) -> None:
        if not self.shapes:
            raise ValueError("a phantom needs at least one shape")
        dims = {s.ndim for s in self.shapes}
        if len(dims) != 1:
            raise ValueError("a phantom mixes 2D and 3D shapes")
        if len(self.attenuations) != len(self.materials):
            raise ValueError("one material name per attenuation is needed")
        if self.attenuations[0] != 0.0:
            raise ValueError("label 0 is the background and has attenuation 0")
        if len(self.attenuations) > 256:
            raise ValueError("at most 255 materials (labels are uint8)")

    @property
    def ndim(self) -> int:
        return self.shapes[0].ndim

    @property
    def num_materials(self) -> int:
        """Materials other than the background."""
        return len(self.attenuations) - 1

    def scaled(self, factor: float) -> LabelledPhantom:
        """Change of length unit: lengths times ``factor``, attenuations divided by it."""
        if not np.isfinite(factor) or factor <= 0:
            raise ValueError(f"scale factor must be positive, got {factor!r}")
        return replace(
            self,
            shapes=tuple(scale_shape(s, factor) for s in self.shapes),
            attenuations=tuple(a / factor for a in self.attenuations),
        )

    def fitted_to(self, grid: VolumeGrid) -> LabelledPhantom:
        """The phantom in the grid's world units, its unit disk filling the grid in-plane."""
        return self.scaled(in_plane_radius(grid))

    def line_integrals(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Exact line integrals (float64, shape ``origins.shape[:-1]``)."""
        return line_integrals(self.shapes, origins, directions)

    def rasterize(self, grid: VolumeGrid, supersample: int = 4) -> np.ndarray:
        """Attenuation image on ``grid`` (float32), each voxel the mean of supersample^ndim samples."""
        return rasterize(self.shapes, grid, supersample=supersample)

    def labels_at_centres(self, grid: VolumeGrid) -> np.ndarray:
        """Label of every voxel centre (point sampling), uint8 of ``grid.shape``."""
        values = rasterize(self.shapes, grid, supersample=1).astype(np.float64)
        cover = rasterize(tuple(replace(s, value=1.0) for s in self.shapes), grid, supersample=1)
        mu = np.asarray(self.attenuations, dtype=np.float64)
        tol = LEVEL_TOLERANCE * max(float(np.abs(mu).max()), 1e-12)
        inside = cover > 0.5
        # a zero value inside a shape is a material with attenuation 0 if there is one (e.g. the
        # ventricles of Shepp-Logan), otherwise a hole (background)
        zero_is_material = bool(np.any(mu[1:] == 0.0))
        best = np.where(inside & zero_is_material, np.inf, np.abs(values))
        labels = np.zeros(grid.shape, dtype=np.uint8)
        for lab in range(1, len(mu)):  # running argmin: no (voxels, labels) array in memory
            dist = np.abs(values - mu[lab])
            closer = dist < best
            labels[closer] = lab
            best = np.where(closer, dist, best)
        off = inside & (best > tol)
        if np.any(off):
            bad = float(values[off][0])
            raise ValueError(
                f"phantom {self.name!r} takes the value {bad:.6g}, which is no material's attenuation"
            )
        labels[~inside] = 0
        return labels

    def label_map(self, grid: VolumeGrid, supersample: int | None = None) -> np.ndarray:
        """Label per voxel (uint8): the majority label of supersample^ndim point samples.

        Default supersampling: 3 in 2D, 2 in 3D (memory grows with supersample^3).
        """
        if supersample is None:
            supersample = 3 if grid.ndim == 2 else 2
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        if supersample == 1:
            return self.labels_at_centres(grid)
        fine = grid.with_shape(tuple(n * supersample for n in grid.shape))
        fine_labels = self.labels_at_centres(fine)
        blocks: list[int] = []
        for n in grid.shape:
            blocks.extend([n, supersample])
        blocked = fine_labels.reshape(blocks)
        sub_axes = tuple(range(1, 2 * grid.ndim, 2))
        best = np.full(grid.shape, -1, dtype=np.int64)
        labels = np.zeros(grid.shape, dtype=np.uint8)
        for lab in range(len(self.attenuations)):  # majority vote; ties go to the lower label
            count = (blocked == lab).sum(axis=sub_axes)
            more = count > best
            labels[more] = lab
            best = np.where(more, count, best)
        return labels

    def attenuation_image(self, labels: np.ndarray) -> np.ndarray:
        """Piecewise-constant image attenuations[labels] (float32)."""
        return np.asarray(self.attenuations, dtype=np.float32)[labels]


@dataclass
class PhantomBuilder:
    """Paint regions in order; each lies inside the material it is painted ``on``.

    ``add(shape, material, on)`` adds ``shape`` (its own ``value`` ignored) with the additive
    increment mu[material] - mu[on]; ``hole(shape, on)`` cuts background out of ``on``. The caller
    guarantees that the shape lies wholly inside a region of ``on`` (background by default);
    ``LabelledPhantom.labels_at_centres`` detects violations that create unknown values.
    """

    name: str
    materials: dict[str, float]

    def __post_init__(self) -> None:
        self._names = ["background", *self.materials]
        self._mu = [0.0, *(float(v) for v in self.materials.values())]
        if len(set(self._mu[1:])) != len(self._mu) - 1:
            raise ValueError(
                "materials need distinct attenuations (labels are told apart by value)"
            )
        self._shapes: list[Shape] = []

    def label(self, material: str) -> int:
        try:
            return self._names.index(material)
        except ValueError:
            raise ValueError(f"unknown material {material!r}; known: {self._names[1:]}") from None

    def add(self, shape: Shape, material: str, on: str = "background") -> PhantomBuilder:
        increment = self._mu[self.label(material)] - self._mu[self.label(on)]
        self._shapes.append(replace(shape, value=increment))
        return self

    def hole(self, shape: Shape, on: str) -> PhantomBuilder:
        return self.add(shape, "background", on)

    def build(self) -> LabelledPhantom:
        return LabelledPhantom(
            name=self.name,
            shapes=tuple(self._shapes),
            attenuations=tuple(self._mu),
            materials=tuple(self._names),
        )


def disk(x: float, y: float, r: float) -> Ellipse:
    """A disk (value set by the builder)."""
    return Ellipse(center=(x, y), axes=(r, r))


def ellipse(x: float, y: float, a: float, b: float, angle_deg: float = 0.0) -> Ellipse:
    return Ellipse(center=(x, y), axes=(a, b), angle_deg=angle_deg)


def polygon(vertices: Sequence[tuple[float, float]] | np.ndarray) -> Polygon:
    return Polygon(vertices=tuple((float(x), float(y)) for x, y in np.asarray(vertices)))


def ball(x: float, y: float, z: float, r: float) -> Ellipsoid:
    return Ellipsoid(center=(x, y, z), axes=(r, r, r))
