"""Attenuation-labelled mesh (ALM, paper A §III-A): triangles with a label each, one attenuation per label.

Coordinates are in *pixel units* of the volume grid (x along columns, y up, origin at the grid
centre), so the paper's lengths (l0 = l1 = 4 px) and step sizes apply unchanged; attenuations are
per pixel. ``to_world`` / the pipeline convert to geometry units. Interface edges and vertices are
derived from the triangles and labels every time they are asked for, never stored twice.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np


@dataclass
class ALM:
    """vertices (V, 2) float64, triangles (F, 3) int64 counter-clockwise, labels (F,) int64,
    attenuations (M,) float64 per label (label 0 = background), domain half extents (hx, hy)."""

    vertices: np.ndarray
    triangles: np.ndarray
    labels: np.ndarray
    attenuations: np.ndarray
    half_extent: tuple[float, float]
    fixed: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.int64)
        self.labels = np.ascontiguousarray(self.labels, dtype=np.int64)
        self.attenuations = np.ascontiguousarray(self.attenuations, dtype=np.float64)
        if self.fixed.shape != (len(self.attenuations),):
            fixed = np.zeros(len(self.attenuations), dtype=bool)
            fixed[0] = True  # background attenuation known (air / vacuum)
            self.fixed = fixed

    @property
    def num_labels(self) -> int:
        return len(self.attenuations)

    def copy(self) -> ALM:
        return ALM(
            self.vertices.copy(),
            self.triangles.copy(),
            self.labels.copy(),
            self.attenuations.copy(),
            self.half_extent,
            self.fixed.copy(),
        )

    def ordered_by_attenuation(self) -> ALM:
        """A copy whose labels 1..M-1 run from the least to the most attenuating material (the
        background stays 0), so label numbers mean the same from one result to the next."""
        order = np.concatenate([[0], 1 + np.argsort(self.attenuations[1:], kind="stable")])
        new_label = np.empty_like(order)
        new_label[order] = np.arange(len(order))
        return ALM(
            self.vertices.copy(),
            self.triangles.copy(),
            new_label[self.labels],
            self.attenuations[order],
            self.half_extent,
            self.fixed[order],
        )

    def areas(self) -> np.ndarray:
        """Signed triangle areas (positive when counter-clockwise)."""
        return triangle_areas(self.vertices, self.triangles)

    def boundary_vertices(self) -> np.ndarray:
        """Mask of vertices on the domain boundary (never moved)."""
        return boundary_mask(self.vertices, self.half_extent)

    def interface_edges(
        self, neighbours: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Directed interface half-edges (a, b) with label ``left`` on their left, ``right`` on the
        right (-1 = outside the domain): arrays (E, 2), (E,), (E,). Domain-boundary edges of
        non-background triangles are included, so every label's region is closed."""
        return interface_edges(self.triangles, self.labels, neighbours)

    def interface_vertices(self) -> np.ndarray:
        """Mask of vertices on at least one interface edge between two labels of the domain."""
        edges, _left, right = self.interface_edges()
        mask = np.zeros(len(self.vertices), dtype=bool)
        inner = edges[right >= 0]
        mask[inner.ravel()] = True
        return mask

    def label_areas(self) -> np.ndarray:
        """Area of each label's region (pixel units squared)."""
        return np.bincount(self.labels, weights=self.areas(), minlength=self.num_labels)

    def rasterize(self, shape: tuple[int, int]) -> np.ndarray:
        """Labels at the pixel centres of an (ny, nx) grid spanning the domain (uint8)."""
        return rasterize_labels(self, shape)

    def image(self, shape: tuple[int, int], supersample: int = 4) -> np.ndarray:
        """Attenuation image on an (ny, nx) grid spanning the domain: each pixel the mean of
        supersample^2 point samples of the piecewise-constant ALM (its area average, as the
        phantoms' truth rasters are made); ``supersample=1`` gives attenuations[labels]."""
        ny, nx = shape
        s = max(1, int(supersample))
        fine = self.attenuations[self.rasterize((ny * s, nx * s))]
        return fine.reshape(ny, s, nx, s).mean(axis=(1, 3)).astype(np.float32)


def triangle_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a = vertices[triangles[:, 0]]
    b = vertices[triangles[:, 1]]
    c = vertices[triangles[:, 2]]
    return 0.5 * (
        (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    )


def boundary_mask(vertices: np.ndarray, half_extent: tuple[float, float]) -> np.ndarray:
    hx, hy = half_extent
    tol = 1e-9 * max(hx, hy)
    return (np.abs(vertices[:, 0]) >= hx - tol) | (np.abs(vertices[:, 1]) >= hy - tol)


def edge_table(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half-edge h = j * F + t runs T[t, j] -> T[t, (j+1) % 3]; returns (half_edges (3F, 2), twin (3F,))
    with twin -1 on the domain boundary."""
    n_tri = len(triangles)
    half = np.concatenate(
        [triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]], axis=0
    )
    n_vert = int(triangles.max()) + 1 if n_tri else 1
    lo = np.minimum(half[:, 0], half[:, 1])
    hi = np.maximum(half[:, 0], half[:, 1])
    key = lo * n_vert + hi
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    twin = np.full(3 * n_tri, -1, dtype=np.int64)
    same = sorted_key[1:] == sorted_key[:-1]
    first = order[:-1][same]
    second = order[1:][same]
    twin[first] = second
    twin[second] = first
    return half, twin


def interface_edges(
    triangles: np.ndarray, labels: np.ndarray, neighbours: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Interface half-edges (a, b), left labels, right labels (-1 outside); ``neighbours`` (F, 3)
    (triangle across edge j, -1 on the boundary) skips rebuilding the adjacency."""
    n_tri = len(triangles)
    if neighbours is None:
        _half, twin = edge_table(triangles)
        neighbours = np.where(twin >= 0, twin % max(n_tri, 1), -1).reshape(3, n_tri).T
    own = np.repeat(labels[:, None], 3, axis=1)
    other = np.where(neighbours >= 0, labels[np.maximum(neighbours, 0)], -1)
    tri_index = np.arange(n_tri)[:, None]
    # each inner interface edge once (from the triangle with the smaller index); boundary edges
    # of labelled triangles close their regions
    inner = (neighbours >= 0) & (own != other) & (tri_index < neighbours)
    outer = (neighbours < 0) & (own != 0)
    t_idx, j_idx = np.nonzero(inner | outer)
    a = triangles[t_idx, j_idx]
    b = triangles[t_idx, (j_idx + 1) % 3]
    return np.stack([a, b], axis=1), own[t_idx, j_idx], other[t_idx, j_idx]


def regular_mesh(
    shape: tuple[int, int], edge_length: float
) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """Near-equilateral triangulation of the (ny, nx) pixel domain with edge length ``edge_length`` px.

    Rows of vertices alternate between a plain and a half-shifted pattern (with the domain's side
    points added), so every boundary vertex lies exactly on the boundary. Returns
    (vertices, CCW triangles, half extents)."""
    ny, nx = shape
    hx, hy = nx / 2.0, ny / 2.0
    n_cols = max(1, int(round(nx / edge_length)))
    n_rows = max(1, int(round(ny / (edge_length * np.sqrt(3.0) / 2.0))))
    dx = nx / n_cols
    ys = -hy + np.arange(n_rows + 1) * (ny / n_rows)
    rows: list[np.ndarray] = []
    points: list[np.ndarray] = []
    start = 0
    for r, y in enumerate(ys):
        if r % 2 == 0:
            xs = -hx + np.arange(n_cols + 1) * dx
        else:
            xs = np.concatenate([[-hx], -hx + (np.arange(n_cols) + 0.5) * dx, [hx]])
        points.append(np.stack([xs, np.full_like(xs, y)], axis=1))
        rows.append(np.arange(start, start + len(xs)))
        start += len(xs)
    vertices = np.concatenate(points)
    tris: list[tuple[int, int, int]] = []
    for lower, upper in zip(rows[:-1], rows[1:], strict=True):
        i = j = 0
        while i < len(lower) - 1 or j < len(upper) - 1:
            # advance along the row whose next point lies further left (zipper triangulation)
            take_lower = j >= len(upper) - 1 or (
                i < len(lower) - 1 and vertices[lower[i + 1], 0] <= vertices[upper[j + 1], 0]
            )
            if take_lower:
                tris.append((lower[i], lower[i + 1], upper[j]))
                i += 1
            else:
                tris.append((lower[i], upper[j + 1], upper[j]))
                j += 1
    triangles = np.asarray(tris, dtype=np.int64)
    area = triangle_areas(vertices, triangles)
    flip = area < 0
    triangles[flip] = triangles[flip][:, [0, 2, 1]]
    return vertices, triangles, (hx, hy)


def circle_alm(shape: tuple[int, int], edge_length: float, radius_fraction: float = 0.5) -> ALM:
    """``init=circle``: one disk (label 1) in the middle of the domain, radius a fraction of the
    half width; attenuation 1 until estimated."""
    vertices, triangles, half = regular_mesh(shape, edge_length)
    centroid = vertices[triangles].mean(axis=1)
    radius = radius_fraction * min(half)
    labels = (np.hypot(centroid[:, 0], centroid[:, 1]) < radius).astype(np.int64)
    return ALM(vertices, triangles, labels, np.array([0.0, 1.0]), half)


@numba.njit(cache=True)
def _rasterize_kernel(vertices, triangles, labels, ny, nx, sx, sy, hx, hy, out):  # noqa: ANN001
    for t in range(triangles.shape[0]):
        a = triangles[t, 0]
        b = triangles[t, 1]
        c = triangles[t, 2]
        ax, ay = vertices[a, 0], vertices[a, 1]
        bx, by = vertices[b, 0], vertices[b, 1]
        cx, cy = vertices[c, 0], vertices[c, 1]
        det = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if det <= 0.0:
            continue
        xmin = min(ax, bx, cx)
        xmax = max(ax, bx, cx)
        ymin = min(ay, by, cy)
        ymax = max(ay, by, cy)
        # pixel centre of column j: x = -hx + (j + 0.5) * sx; of row i: y = hy - (i + 0.5) * sy
        j0 = max(0, int(np.ceil((xmin + hx) / sx - 0.5)))
        j1 = min(nx - 1, int(np.floor((xmax + hx) / sx - 0.5)))
        i0 = max(0, int(np.ceil((hy - ymax) / sy - 0.5)))
        i1 = min(ny - 1, int(np.floor((hy - ymin) / sy - 0.5)))
        for i in range(i0, i1 + 1):
            py = hy - (i + 0.5) * sy
            for j in range(j0, j1 + 1):
                px = -hx + (j + 0.5) * sx
                w0 = (bx - px) * (cy - py) - (by - py) * (cx - px)
                w1 = (cx - px) * (ay - py) - (cy - py) * (ax - px)
                w2 = (ax - px) * (by - py) - (ay - py) * (bx - px)
                # half-open test so shared edges assign each centre once
                if w0 >= 0.0 and w1 >= 0.0 and w2 >= 0.0:
                    out[i, j] = labels[t]


def rasterize_labels(alm: ALM, shape: tuple[int, int]) -> np.ndarray:
    """Label of the triangle holding each pixel centre of an (ny, nx) grid over the domain."""
    ny, nx = shape
    hx, hy = alm.half_extent
    out = np.zeros((ny, nx), dtype=np.int64)
    _rasterize_kernel(
        alm.vertices, alm.triangles, alm.labels, ny, nx, 2 * hx / nx, 2 * hy / ny, hx, hy, out
    )
    return out.astype(np.uint8)


def alm_to_json(alm: ALM, voxel_size: float = 1.0, units: str = "mm") -> dict:
    """Plain-JSON ALM in world units (vertices scaled by the voxel size, attenuations per unit length)."""
    return {
        "format": "tomoseg-alm",
        "version": 1,
        "units": units,
        "vertices": (alm.vertices * voxel_size).tolist(),
        "triangles": alm.triangles.tolist(),
        "labels": alm.labels.tolist(),
        "attenuations": (alm.attenuations / voxel_size).tolist(),
    }


def label_components(alm: ALM, label: int) -> int:
    """Number of connected regions of ``label`` (triangles joined across shared edges)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_tri = len(alm.triangles)
    _half, twin = edge_table(alm.triangles)
    own = np.arange(3 * n_tri)
    tri_a, tri_b = own % n_tri, np.where(twin >= 0, twin % n_tri, -1)
    keep = (twin >= 0) & (alm.labels[tri_a] == label) & (alm.labels[np.maximum(tri_b, 0)] == label)
    graph = coo_matrix((np.ones(int(keep.sum())), (tri_a[keep], tri_b[keep])), shape=(n_tri, n_tri))
    _n, comp = connected_components(graph, directed=False)
    return int(len(np.unique(comp[alm.labels == label])))
