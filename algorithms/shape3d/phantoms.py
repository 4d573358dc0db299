"""Watertight test objects of paper B §5 (our own): a star, two blobs, two genus-1 shapes, a core-shell particle.

Objects are defined in the normalised domain (-1, 1)^3 and scaled to a geometry by
``normalisation_scale``. Genus-0 shapes are star-shaped radial functions over a fine icosphere
(watertight by construction); genus-1 shapes are swept tubes. The ``PHANTOMS`` providers make
``tomoseg simulate`` datasets by exact ray casting (``raycast.py``, supersampled), not with the
projector that reconstructs them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from algorithms.geometry import Parallel3D, VolumeGrid
from algorithms.shape3d.mesh import MeshPart, icosphere, mesh_volume

_TILT = Rotation.from_euler(
    "xyz", [0.37, -0.52, 0.81]
).as_matrix()  # generic pose: no grid alignment


def normalised_parallel3d(n: int, angles_deg: np.ndarray, units: str = "px") -> Parallel3D:
    """Parallel beam over the normalised domain: an n³ volume and an n × n detector on (-1, 1)."""
    return Parallel3D(
        angles=tuple(np.deg2rad(angles_deg)),
        volume=VolumeGrid(shape=(n, n, n), voxel_size=(2.0 / n,) * 3),
        det_rows=n,
        det_cols=n,
        det_spacing=(2.0 / n, 2.0 / n),
        units=units,
    )


def _radial(fn, subdivisions: int = 5) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    v, f = icosphere(1.0, subdivisions)
    d = v / np.linalg.norm(v, axis=1, keepdims=True)
    return d * fn(d)[:, None], f


def star(subdivisions: int = 5) -> MeshPart:
    """A star-like body: a sphere with 14 smooth spikes (cube corners and face centres)."""
    dirs = np.array(
        [[s0, s1, s2] for s0 in (-1, 1) for s1 in (-1, 1) for s2 in (-1, 1)], dtype=float
    ) / np.sqrt(3)
    dirs = np.vstack([dirs, np.eye(3), -np.eye(3)])

    def r(d: np.ndarray) -> np.ndarray:
        return 0.42 + 0.3 * (np.clip(d @ dirs.T, 0, None) ** 12).sum(axis=1)

    v, f = _radial(r, subdivisions)
    return MeshPart(v @ _TILT.T, f, inside=1)


def blob_a(subdivisions: int = 5) -> MeshPart:
    """A smooth genus-0 blob (low-order harmonics)."""

    def r(d: np.ndarray) -> np.ndarray:
        x, y, z = d.T
        return 0.55 + 0.1 * np.sin(3 * x + 1.0) * np.cos(2 * y) + 0.08 * z * x - 0.06 * y**2

    v, f = _radial(r, subdivisions)
    return MeshPart(v * np.array([1.0, 0.85, 0.8]) @ _TILT.T, f, inside=1)


def blob_b(subdivisions: int = 5) -> MeshPart:
    """A peanut: two lobes joined by a waist."""

    def r(d: np.ndarray) -> np.ndarray:
        x, y, z = d.T
        return 0.42 * (1.0 + 0.45 * x**2 - 0.25 * y**2) + 0.05 * np.sin(4 * z)

    v, f = _radial(r, subdivisions)
    return MeshPart(v * np.array([1.25, 0.9, 0.85]) @ _TILT.T, f, inside=1)


def _tube(center, minor, sections: int = 96, ring: int = 48) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """A closed tube around the closed curve ``center(t)`` with radius ``minor(t)`` (genus 1)."""
    t = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    s = np.linspace(0, 2 * np.pi, ring, endpoint=False)
    c = center(t)  # (n, 3)
    tangent = center(t + 1e-4) - center(t - 1e-4)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    n1 = np.cross(tangent, up)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(tangent, n1)
    rad = minor(t)[:, None, None]
    ring_pts = np.cos(s)[None, :, None] * n1[:, None] + np.sin(s)[None, :, None] * n2[:, None]
    verts = (c[:, None] + rad * ring_pts).reshape(-1, 3)
    faces = []
    for i in range(sections):
        for j in range(ring):
            a = i * ring + j
            b = ((i + 1) % sections) * ring + j
            c2 = ((i + 1) % sections) * ring + (j + 1) % ring
            d = i * ring + (j + 1) % ring
            faces += [[a, b, c2], [a, c2, d]]
    f = np.asarray(faces, dtype=np.int64)
    if mesh_volume(verts, f) < 0:
        f = f[:, ::-1].copy()
    return verts, f


def ring_a() -> MeshPart:
    """A genus-1 ring with a wavy cross-section."""
    v, f = _tube(
        lambda t: np.stack([0.5 * np.cos(t), 0.5 * np.sin(t), 0.06 * np.sin(2 * t)], axis=1),
        lambda t: 0.17 + 0.05 * np.cos(3 * t),
    )
    return MeshPart(v @ _TILT.T, f, inside=1)


def ring_b() -> MeshPart:
    """A genus-1 handle: an elliptic, bent loop."""
    v, f = _tube(
        lambda t: np.stack([0.6 * np.cos(t), 0.38 * np.sin(t), 0.15 * np.cos(2 * t)], axis=1),
        lambda t: 0.14 + 0.03 * np.sin(t),
    )
    return MeshPart(v @ Rotation.from_euler("zx", [0.6, 0.9]).as_matrix().T, f, inside=1)


SINGLE_OBJECTS = {
    "star": (star, "sphere"),
    "blob_a": (blob_a, "sphere"),
    "blob_b": (blob_b, "sphere"),
    "ring_a": (ring_a, "torus"),
    "ring_b": (ring_b, "torus"),
}


def _superellipsoid(
    half: np.ndarray, power: float, subdivisions: int = 5
) -> tuple[np.ndarray, np.ndarray]:
    """|x/a|^p + |y/b|^p + |z/c|^p = 1 (p = 2 an ellipsoid, large p a rounded box)."""
    v, f = icosphere(1.0, subdivisions)
    d = v / np.linalg.norm(v, axis=1, keepdims=True)
    rho = (np.abs(d / half) ** power).sum(axis=1) ** (-1.0 / power)
    return d * rho[:, None], f


def core_shell(subdivisions: int = 5) -> list[MeshPart]:
    """A nanocube-like particle: a rounded-cube core (label 2) in a bipyramid-like shell (label 1).

    The shell is a superellipsoid with p = 1.4 (an octahedron-like bipyramid with rounded tips);
    the core a rounded cube (p = 6), off-centre, so a shell of clearly unequal thickness.
    """
    rot = Rotation.from_euler("xyz", [0.21, 0.33, -0.47]).as_matrix()
    vs, fs = _superellipsoid(np.array([0.62, 0.55, 0.7]), 1.4, subdivisions)
    vc, fc = _superellipsoid(np.array([0.2, 0.2, 0.2]), 6.0, subdivisions)
    vc = vc + np.array([0.04, -0.03, 0.05])
    return [
        MeshPart(vs @ rot.T, fs, inside=1, outside=0),
        MeshPart(vc @ rot.T, fc, inside=2, outside=1),
    ]


CORE_SHELL_ATTENUATIONS = {1: 1.0, 2: 2.5}  # shell (Ag-like), core (Au-like), per normalised unit


def _voxel_means(parts: list, mu: np.ndarray, grid: Any, sub: int = 2) -> np.ndarray:
    """The truth as voxel means of sub^3 samples, like the analytic phantoms' 2 x 2 x 2 (the
    voxel-centre labels alone were 20 % off a finer truth at the surfaces)."""
    from algorithms.shape3d.raycast import voxelize

    fine = grid.with_shape(tuple(n * sub for n in grid.shape))
    labels = np.zeros(fine.shape, dtype=np.uint8)
    for p in parts:
        labels[voxelize(p.vertices, p.faces, fine)] = p.inside
    blocks: list[int] = []
    for n in grid.shape:
        blocks += [n, sub]
    return mu[labels].reshape(blocks).mean(axis=(1, 3, 5), dtype=np.float64).astype(np.float32)


def _provider(name, make_parts, attenuations, materials):  # noqa: ANN001, ANN202
    """The simulate() provider of phantom ``name``; ``materials`` names labels 0, 1, ..."""

    def provide(request):  # noqa: ANN001, ANN202
        from algorithms.geometry import Cone3D, Parallel3D
        from algorithms.shape3d.raycast import raycast_mesh, voxelize
        from algorithms.shape3d.reconstruct import normalisation_scale
        from algorithms.simulate import SimulatedData

        geo = request.geometry
        if not isinstance(geo, Parallel3D | Cone3D):
            raise ValueError(
                f"the shape3d phantoms are 3D: use parallel3d or cone3d, not {geo.type}"
            )
        scale = normalisation_scale(geo)
        parts = [p.scaled(scale) for p in make_parts()]
        clean = np.zeros(geo.data_shape)
        labels = np.zeros(geo.volume.shape, dtype=np.uint8)
        for p in parts:
            jump = (attenuations[p.inside] - attenuations.get(p.outside, 0.0)) / scale
            clean += raycast_mesh(
                p.vertices, p.faces, jump, geo, supersample=min(request.supersample, 3)
            )
            labels[voxelize(p.vertices, p.faces, geo.volume)] = p.inside
        mu = np.array(
            [0.0] + [attenuations[k] / scale for k in sorted(attenuations)], dtype=np.float32
        )
        return SimulatedData(
            geometry=geo,
            clean=clean.astype(np.float32),
            volume=_voxel_means(parts, mu, geo.volume),
            labels=labels,
            attenuations=mu,
            materials=tuple(materials),
            meta={"phantom": name, "volumes": {p.inside: float(p.volume) for p in parts}},
        )

    return provide


PHANTOMS = {
    **{
        f"mesh-{name}": _provider(
            f"mesh-{name}", lambda m=make: [m()], {1: 1.0}, ("background", "object")
        )
        for name, (make, _) in SINGLE_OBJECTS.items()
    },
    "core-shell": _provider(
        "core-shell", core_shell, CORE_SHELL_ATTENUATIONS, ("background", "shell", "core")
    ),
}
