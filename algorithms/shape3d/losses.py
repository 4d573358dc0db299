"""Mesh regularisers of paper B eq. 9-11, the nested-part penalty, and the non-intersection check."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from algorithms.shape3d.raycast import points_inside


@dataclass(frozen=True)
class MeshStructure:
    """Index arrays the regularisers need, built once per (re)meshing.

    ``edges`` (E, 2); ``edge_faces`` (E, 2) the two faces of each edge (closed mesh);
    ``edge_opposite`` (E, 2) the vertex of each of those faces that is not on the edge;
    ``degree`` (V,) the number of neighbours of each vertex.
    """

    faces: torch.Tensor
    edges: torch.Tensor
    edge_opposite: torch.Tensor
    degree: torch.Tensor

    @staticmethod
    def build(faces: torch.Tensor, num_vertices: int) -> MeshStructure:
        f = faces.long()
        directed = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        opposite = torch.cat([f[:, 2], f[:, 0], f[:, 1]])
        lo = directed.min(dim=1).values
        hi = directed.max(dim=1).values
        key = lo * num_vertices + hi
        order = torch.argsort(key, stable=True)
        key_sorted = key[order]
        # Each undirected edge of a closed manifold appears exactly twice, adjacent after sorting.
        if key_sorted.numel() % 2 or not torch.equal(key_sorted[0::2], key_sorted[1::2]):
            raise ValueError(
                "the mesh is not a closed manifold (an edge is not shared by two faces)"
            )
        first, second = order[0::2], order[1::2]
        edges = torch.stack([lo[first], hi[first]], dim=1)
        edge_opposite = torch.stack([opposite[first], opposite[second]], dim=1)
        degree = torch.zeros(num_vertices, dtype=torch.float64)
        ones = torch.ones(edges.shape[0], dtype=torch.float64)
        degree.index_add_(0, edges[:, 0], ones)
        degree.index_add_(0, edges[:, 1], ones)
        return MeshStructure(f, edges, edge_opposite, degree)

    def to(self, device: torch.device, dtype: torch.dtype) -> MeshStructure:
        return MeshStructure(
            self.faces.to(device),
            self.edges.to(device),
            self.edge_opposite.to(device),
            self.degree.to(device=device, dtype=dtype),
        )


def umbrella(x: torch.Tensor, s: MeshStructure) -> torch.Tensor:
    """The uniform Laplacian per vertex: x_k - mean of its neighbours."""
    nbr = torch.zeros_like(x)
    nbr.index_add_(0, s.edges[:, 0], x[s.edges[:, 1]])
    nbr.index_add_(0, s.edges[:, 1], x[s.edges[:, 0]])
    return x - nbr / s.degree[:, None].clamp(min=1)


def laplacian_term(
    x: torch.Tensor, s: MeshStructure, reference: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. 9 (uniform Laplacian), averaged over vertices: mean_k ||x_k - mean of neighbours||^2;
    with ``reference`` (V, 3), the penalty is on the Laplacian's departure from it."""
    lap = umbrella(x, s)
    if reference is not None:
        lap = lap - reference
    return lap.square().sum(dim=1).mean()


def smoothed_curvature_normal(
    x: torch.Tensor, normals: torch.Tensor, s: MeshStructure, passes: int
) -> torch.Tensor:
    """The umbrella's normal component after ``passes`` rounds of averaging with the neighbours
    (a kernel of about 0.9 sqrt(passes) edges), along ``normals``: the shape's own curvature at
    scales above the kernel, without the vertex noise."""
    h = (umbrella(x, s) * normals).sum(dim=1, keepdim=True)
    for _ in range(passes):
        acc = h.clone()
        acc.index_add_(0, s.edges[:, 0], h[s.edges[:, 1]])
        acc.index_add_(0, s.edges[:, 1], h[s.edges[:, 0]])
        h = acc / (1 + s.degree[:, None].clamp(min=1))
    return h * normals


def edge_term(x: torch.Tensor, s: MeshStructure) -> torch.Tensor:
    """Eq. 10 averaged: half the mean squared edge length (the authors' normalisation)."""
    d = x[s.edges[:, 0]] - x[s.edges[:, 1]]
    return 0.5 * d.square().sum(dim=1).mean()


def flatten_term(x: torch.Tensor, s: MeshStructure) -> torch.Tensor:
    """Eq. 11 averaged over edges: mean_e (1 - cos theta_e)^2, theta_e between adjacent normals."""
    a, b = x[s.edges[:, 0]], x[s.edges[:, 1]]
    c, d = x[s.edge_opposite[:, 0]], x[s.edge_opposite[:, 1]]
    e = b - a
    n0 = torch.linalg.cross(e, c - a)
    n1 = -torch.linalg.cross(e, d - a)
    cos = (n0 * n1).sum(dim=1) / (n0.norm(dim=1) * n1.norm(dim=1) + 1e-12)
    return (1.0 - cos).square().mean()


def vertex_normals(x: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals (V, 3)."""
    tri = x[faces]
    fn = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = torch.zeros_like(x)
    for k in range(3):
        vn.index_add_(0, faces[:, k], fn)
    return vn / (vn.norm(dim=1, keepdim=True) + 1e-12)


def nesting_penalty(
    x_inner: torch.Tensor,
    x_outer: torch.Tensor,
    faces_inner: torch.Tensor,
    faces_outer: torch.Tensor,
    margin: float,
) -> torch.Tensor:
    """Keeps an inner surface inside an outer one, ``margin`` apart (signed distances, one-sided).

    The signed distance of a point to a surface is approximated by its offset from the nearest
    vertex along that vertex's normal (nearest neighbours from a k-d tree on detached positions);
    violations are penalised quadratically: mean relu(d_inner_to_outer + margin)^2 +
    mean relu(margin - d_outer_to_inner)^2.
    """
    xi, xo = x_inner.detach().cpu().numpy(), x_outer.detach().cpu().numpy()
    near_o = torch.as_tensor(cKDTree(xo).query(xi)[1], device=x_inner.device)
    near_i = torch.as_tensor(cKDTree(xi).query(xo)[1], device=x_inner.device)
    n_o = vertex_normals(x_outer.detach(), faces_outer)
    n_i = vertex_normals(x_inner.detach(), faces_inner)
    d_in = ((x_inner - x_outer[near_o]) * n_o[near_o]).sum(dim=1)  # < 0: inside the outer
    d_out = ((x_outer - x_inner[near_i]) * n_i[near_i]).sum(dim=1)  # > 0: outside the inner
    return torch.relu(d_in + margin).square().mean() + torch.relu(margin - d_out).square().mean()


def nesting_violations(
    inner: tuple[np.ndarray, np.ndarray], outer: tuple[np.ndarray, np.ndarray]
) -> dict[str, int]:
    """Exact vertex-level check: inner vertices outside the outer surface, outer vertices inside the inner."""
    vi, fi = inner
    vo, fo = outer
    inner_out = int((~points_inside(vi, vo, fo)).sum())
    outer_in = int(points_inside(vo, vi, fi).sum())
    return {"inner_vertices_outside": inner_out, "outer_vertices_inside": outer_in}
