"""Labelled triangle meshes: templates (sphere, torus, nested), volumes, watertightness, isotropic remeshing."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import trimesh


@dataclass(frozen=True)
class MeshPart:
    """One closed, outward-oriented surface: material ``inside`` within, ``outside`` around it.

    Labels index the attenuation vector (0 = background). Coordinates are in whatever frame the
    caller uses (normalised during the fit, world units in results).
    """

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    inside: int
    outside: int = 0

    @property
    def volume(self) -> float:
        return mesh_volume(self.vertices, self.faces)

    def scaled(self, factor: float) -> MeshPart:
        return replace(self, vertices=self.vertices * factor)


def icosphere(radius: float, subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Icosphere (20 * 4**subdivisions faces; 3 gives the paper's 1280), outward oriented."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def torus(
    major: float, minor: float, sections: int = 40, rotation: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Torus about z (2 * sections^2 faces; 40 gives the paper's 3200), outward oriented."""
    m = trimesh.creation.torus(
        major_radius=major, minor_radius=minor, major_sections=sections, minor_sections=sections
    )
    v = np.asarray(m.vertices, dtype=np.float64)
    if rotation is not None:
        v = v @ np.asarray(rotation, dtype=np.float64).T
    f = np.asarray(m.faces, dtype=np.int64)
    if mesh_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    return v, f


def template(name: str, radius: float = 0.4, tube: float = 0.6) -> list[MeshPart]:
    """Initial surfaces in the normalised domain (-1, 1)^3 (paper B §5.1, §5.2).

    ``sphere``: icosphere of ``radius`` (1280 faces); ``torus``: R = 1.2 radius, r = ``tube``
    radius (the authors' 0.48 / 0.24 at radius 0.4 and tube 0.6; 3200 faces); ``nested``: two
    icospheres, the inner one at half the radius, labels 1 (shell) and 2 (core).
    """
    if name == "sphere":
        v, f = icosphere(radius)
        return [MeshPart(v, f, inside=1)]
    if name == "torus":
        v, f = torus(1.2 * radius, tube * radius)
        return [MeshPart(v, f, inside=1)]
    if name == "nested":
        vo, fo = icosphere(radius)
        vi, fi = icosphere(0.5 * radius)
        return [MeshPart(vo, fo, inside=1, outside=0), MeshPart(vi, fi, inside=2, outside=1)]
    raise ValueError(f"unknown template {name!r}; expected 'sphere', 'torus' or 'nested'")


def concat_parts(parts: list[MeshPart]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, face_labels (F, 2) inside/outside, vertex_part (V,)) of all parts."""
    verts, faces, labels, vpart = [], [], [], []
    offset = 0
    for i, p in enumerate(parts):
        verts.append(p.vertices)
        faces.append(p.faces + offset)
        labels.append(np.tile([p.inside, p.outside], (len(p.faces), 1)))
        vpart.append(np.full(len(p.vertices), i))
        offset += len(p.vertices)
    return (
        np.concatenate(verts),
        np.concatenate(faces).astype(np.int64),
        np.concatenate(labels).astype(np.int64),
        np.concatenate(vpart),
    )


def split_vertices(parts: list[MeshPart], vertices: np.ndarray) -> list[MeshPart]:
    """The parts with their vertices replaced by consecutive rows of ``vertices``."""
    out, offset = [], 0
    for p in parts:
        n = len(p.vertices)
        out.append(replace(p, vertices=np.asarray(vertices[offset : offset + n], dtype=np.float64)))
        offset += n
    return out


def mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed enclosed volume (divergence theorem); positive for outward orientation."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def is_closed_manifold(faces: np.ndarray) -> bool:
    """Every directed edge appears once and its reverse once (closed, consistently oriented)."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return False
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    nv = int(f.max()) + 1
    keys = directed[:, 0] * nv + directed[:, 1]
    rev = directed[:, 1] * nv + directed[:, 0]
    uniq, counts = np.unique(keys, return_counts=True)
    if np.any(counts != 1):
        return False
    return bool(np.all(np.isin(rev, uniq)))


def remesh(
    vertices: np.ndarray, faces: np.ndarray, target_faces: int
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Isotropic remesh to about ``target_faces`` faces by ACVD clustering (pyacvd, MIT).

    Returns (vertices, faces, ok). The result is repaired (normals made consistent and outward)
    and checked to be a closed manifold with positive volume. ACVD can leave a non-manifold
    cluster on a strongly deformed surface, so a failed result is retried with slightly different
    cluster counts (a different clustering); when every try fails, the input is returned
    unchanged with ``ok`` False (the caller records it).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    for factor in (1.0, 0.96, 1.04, 0.92):
        result = _acvd(v, f, max(12, int(int(target_faces) * factor) // 2 + 2))
        if result is not None:
            return result[0], result[1], True
    return v, f, False


def _acvd(
    v: np.ndarray, f: np.ndarray, target_vertices: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """One ACVD clustering to ``target_vertices``; None unless a closed, positive-volume mesh."""
    import warnings

    import pyacvd
    import pyvista as pv

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pyacvd uses deprecated pyvista accessors
            poly = pv.PolyData(v, np.hstack([np.full((len(f), 1), 3), f]).ravel())
            clus = pyacvd.Clustering(poly)
            # ACVD needs several input vertices per cluster.
            while clus.mesh.n_points < 4 * target_vertices:
                clus.subdivide(2)
            clus.cluster(target_vertices)
            out = clus.create_mesh()
            nv = np.asarray(out.points, dtype=np.float64)
            nf = np.asarray(out.faces).reshape(-1, 4)[:, 1:].astype(np.int64)
            tm = trimesh.Trimesh(nv, nf, process=True)
            trimesh.repair.fix_normals(tm)
            nv, nf = np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64)
    except Exception:  # noqa: BLE001 - any remesher failure counts as a failed try
        return None
    if not is_closed_manifold(nf) or mesh_volume(nv, nf) <= 0:
        return None
    return nv, nf


def to_trimesh(part: MeshPart) -> trimesh.Trimesh:
    return trimesh.Trimesh(part.vertices, part.faces, process=False)
