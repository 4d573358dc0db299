"""``mesh.glb`` (glTF 2.0 binary) of labelled parts, via trimesh, in metres as glTF requires."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from algorithms.io._atomic import atomic_write_path

# Length of one geometry unit in metres. Pixel-like units have no physical size: kept as 1.
UNIT_TO_METRES: dict[str, float] = {
    "m": 1.0,
    "cm": 1e-2,
    "mm": 1e-3,
    "um": 1e-6,
    "µm": 1e-6,
    "micron": 1e-6,
    "nm": 1e-9,
    "px": 1.0,
    "pixel": 1.0,
    "voxel": 1.0,
}


def metres_per_unit(units: str) -> float:
    """Scale from the geometry's ``units`` to metres; ValueError for an unknown unit."""
    key = units.strip().lower() if units != "µm" else units
    if key not in UNIT_TO_METRES:
        raise ValueError(f"unknown length unit {units!r}; known: {', '.join(UNIT_TO_METRES)}")
    return UNIT_TO_METRES[key]


@dataclass
class MeshPart:
    """One material part: a triangle mesh in world coordinates of the geometry (its units).

    ``vertices`` (V, 3), or (V, 2) for 2D results (placed at z = 0); ``faces`` (F, 3) vertex
    indices, counter-clockwise seen from outside. ``volume`` is the part's volume (area in 2D) in
    units cubed (squared); None computes it from the mesh.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    label: int
    attenuation: float
    volume: float | None = None


def _part_measure(vertices: np.ndarray, faces: np.ndarray, flat: bool) -> float:
    """Area (flat 2D parts) or enclosed volume (closed 3D parts), in geometry units."""
    tri = vertices[faces]
    if flat:
        e1, e2 = tri[:, 1, :2] - tri[:, 0, :2], tri[:, 2, :2] - tri[:, 0, :2]
        return float(np.abs(0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])).sum())
    # divergence theorem: sum of signed tetrahedra against the origin
    return float(abs(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0))


def write_mesh_glb(
    path: str | os.PathLike[str], parts: Sequence[MeshPart], units: str = "mm"
) -> Path:
    """Write one glTF node (and mesh) per part, named after it, with node ``extras``
    ``{label, attenuation, volume, units}`` (mesh ``extras`` the same, ``units`` as
    ``geometry_units``); vertex coordinates converted to metres.
    """
    import trimesh

    if not parts:
        raise ValueError("no mesh parts to write")
    scale = metres_per_unit(units)
    scene = trimesh.Scene()
    names: set[str] = set()
    for part in parts:
        if part.name in names:
            raise ValueError(f"two mesh parts are named {part.name!r}")
        names.add(part.name)
        verts = np.asarray(part.vertices, dtype=np.float64)
        faces = np.asarray(part.faces, dtype=np.int64)
        if verts.ndim != 2 or verts.shape[1] not in (2, 3):
            raise ValueError(
                f"part {part.name!r}: vertices must be (V, 2) or (V, 3), got {verts.shape}"
            )
        if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and faces.max() >= len(verts)):
            raise ValueError(f"part {part.name!r}: faces must be (F, 3) indices into the vertices")
        flat = verts.shape[1] == 2
        if flat:
            verts = np.column_stack([verts, np.zeros(len(verts))])
        measure = part.volume if part.volume is not None else _part_measure(verts, faces, flat)
        extras = {
            "label": int(part.label),
            "attenuation": float(part.attenuation),
            "volume": float(measure),
            "units": units,
        }
        mesh = trimesh.Trimesh(vertices=verts * scale, faces=faces, process=False)
        # Readers such as trimesh take a *mesh*'s extras.units as its coordinate unit; the
        # coordinates are metres, so the mesh carries the geometry's unit under another name
        # and the node keeps the contract's extras.units (the unit of ``volume``).
        mesh.metadata.update({k: v for k, v in extras.items() if k != "units"})
        mesh.metadata["geometry_units"] = units
        scene.add_geometry(mesh, node_name=part.name, geom_name=part.name, metadata=dict(extras))
    blob = scene.export(file_type="glb")
    final = Path(path)
    with atomic_write_path(final) as tmp:
        tmp.write_bytes(blob)
    return final
