"""Differentiable forward projector of closed triangle meshes (paper B eq. 1-8), parallel and cone beam.

For each detector pixel the projection is the sum over the faces covering it of
``sign(n . d) * (mu_in - mu_out) * t``, where ``t`` is the exact distance along the ray from a
reference (the plane through the origin for parallel beam, the source for cone beam) to the face's
plane (paper B eq. 1, 2, 5, 6). For a closed mesh this is the exact chord length times the
attenuation jump, and it is continuous in the vertex positions, so the gradient with the coverage
held fixed (eq. 3, 4, 7, 8) is the true gradient almost everywhere.

Implementation (pure torch, the same code on CPU and CUDA):
- vertices are projected to detector pixel coordinates for a chunk of angles;
- every (face, angle) gets its bounding box of pixel centres; candidates are enumerated with
  ``repeat_interleave`` and tested with edge functions; edge-function coefficients are computed
  once per mesh *edge* and negated exactly for the second face, so with a top-left fill rule a
  pixel centre on a shared edge is claimed by exactly one of the two faces;
- depth is a per-face affine function of the local pixel offset (parallel beam), or its reciprocal
  times the ray length (cone beam: 1/lambda is affine on a flat detector, perspective-correct);
- the pixel accumulation is an autograd Function with a hand-written backward that gathers the
  output gradient into the per-face plane coefficients; the rest (plane coefficients from vertex
  positions and attenuations) is ordinary autograd on small (face, angle) tensors;
- the signed coverage count of every pixel (entries minus exits) is zero for a closed mesh; pixels
  where it is not (a transiently broken mesh) are reported so the loss can exclude them.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch

from algorithms.geometry import Cone3D, Parallel3D
from algorithms.operators.base import resolve_device

# Faces whose projected doubled area (pixel^2) is below this are edge-on: no pixel centre can be
# robustly inside them, and their plane would divide by ~0.
_EDGE_ON_AREA = 1e-9


@dataclass(frozen=True)
class ProjectionOutput:
    """Result of one mesh projection.

    ``projections``: (angles, rows, cols) float tensor (differentiable);
    ``coverage``: (angles, rows, cols) int32 signed count of covering faces (0 for a closed mesh);
    ``broken``: bool mask of pixels whose signed count is not zero (odd crossings), to exclude.
    """

    projections: torch.Tensor
    coverage: torch.Tensor
    broken: torch.Tensor

    @property
    def num_broken(self) -> int:
        return int(self.broken.sum())


class _Accumulate(torch.autograd.Function):
    """out[pixel] += k[fa] * h(e[fa] + a[fa] * dc + b[fa] * dr), h = identity or reciprocal.

    Inputs: ``coef`` (n_fa, 3) = (e, a, b), ``weight`` (n_fa,) = k, candidate arrays ``fa`` (N,)
    int, ``offsets`` (N, 2) float (dc, dr) and ``pixel`` (N,) int flat output index; ``size`` the
    flat output length. The backward is analytic: it gathers the output gradient at each candidate
    and scatters it into the coefficients of the candidate's face.
    """

    @staticmethod
    def forward(ctx, coef, weight, fa, offsets, pixel, size, reciprocal):  # noqa: ANN001, ANN205
        q = _plane(coef, fa, offsets)
        h = 1.0 / q if reciprocal else q
        out = torch.zeros(size, dtype=coef.dtype, device=coef.device)
        out.index_add_(0, pixel, weight.index_select(0, fa) * h)
        ctx.save_for_backward(coef, weight, fa, offsets, pixel)
        ctx.reciprocal = reciprocal
        return out

    @staticmethod
    def backward(ctx, grad_out):  # noqa: ANN001, ANN205
        coef, weight, fa, offsets, pixel = ctx.saved_tensors
        g = grad_out.index_select(0, pixel)
        q = _plane(coef, fa, offsets)
        n_fa = coef.shape[0]
        grad_coef = grad_weight = None
        if ctx.reciprocal:
            h = 1.0 / q
            dh = -(h * h)
        else:
            h = q
            dh = None
        if ctx.needs_input_grad[1]:
            grad_weight = torch.zeros(n_fa, dtype=coef.dtype, device=coef.device)
            grad_weight.index_add_(0, fa, g * h)
        if ctx.needs_input_grad[0]:
            gk = g * weight.index_select(0, fa)
            if dh is not None:
                gk = gk * dh
            basis = torch.cat([gk[:, None], gk[:, None] * offsets], dim=1)
            grad_coef = torch.zeros_like(coef)
            grad_coef.index_add_(0, fa, basis)
        return grad_coef, grad_weight, None, None, None, None, None


def _plane(coef: torch.Tensor, fa: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    c = coef.index_select(0, fa)
    return c[:, 0] + c[:, 1] * offsets[:, 0] + c[:, 2] * offsets[:, 1]


@dataclass(frozen=True)
class MeshTopology:
    """Edge structure of a triangle mesh that the rasteriser needs (depends on faces only).

    ``edges`` (E, 2) with lo < hi; ``face_edges`` (F, 3) the edge of (v0, v1), (v1, v2), (v2, v0);
    ``face_edge_sign`` (F, 3) +1 where the face runs along its edge from lo to hi, else -1.
    """

    edges: torch.Tensor
    face_edges: torch.Tensor
    face_edge_sign: torch.Tensor

    @staticmethod
    def from_faces(faces: torch.Tensor) -> MeshTopology:
        f = faces.long()
        directed = torch.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], dim=1)  # (F, 3, 2)
        lo = directed.min(dim=2).values
        hi = directed.max(dim=2).values
        sign = torch.where(directed[..., 0] == lo, 1, -1).to(torch.int8)
        keys = lo * (int(f.max()) + 1 if f.numel() else 1) + hi
        uniq, inverse = torch.unique(keys.reshape(-1), return_inverse=True)
        nv = int(f.max()) + 1 if f.numel() else 1
        edges = torch.stack([uniq // nv, uniq % nv], dim=1)
        return MeshTopology(edges=edges, face_edges=inverse.reshape(-1, 3), face_edge_sign=sign)


class MeshProjector:
    """Projects closed triangle meshes for a ``parallel3d`` or ``cone3d`` geometry.

    Call with ``vertices`` (V, 3) in world units (x, y, z of contract §1), ``faces`` (F, 3) long
    (outward orientation: counter-clockwise seen from outside), ``face_weights`` (F,) the jump
    mu_inside - mu_outside across each face (per unit length of the geometry's units). Returns a
    :class:`ProjectionOutput` with projections of shape (angles, rows, cols).
    ``max_candidates`` bounds the (face, pixel) candidates held at once (angles are chunked).
    """

    def __init__(
        self,
        geometry: Parallel3D | Cone3D,
        device: str | torch.device = "cpu",
        max_candidates: int = 1_000_000,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if not isinstance(geometry, Parallel3D | Cone3D):
            raise TypeError(
                f"the mesh projector needs a parallel3d or cone3d geometry, got {type(geometry).__name__}"
            )
        self.geometry = geometry
        self.device = resolve_device(device)
        self.dtype = dtype
        self.max_candidates = int(max_candidates)
        self.cone = isinstance(geometry, Cone3D)
        self.rows, self.cols = int(geometry.det_rows), int(geometry.det_cols)
        self.shape = geometry.data_shape
        ang = geometry.angles_array()
        self._cos = torch.tensor(np.cos(ang), dtype=dtype, device=self.device)
        self._sin = torch.tensor(np.sin(ang), dtype=dtype, device=self.device)
        self._ray_length: torch.Tensor | None = None
        if self.cone:
            self._ray_length = self._cone_ray_lengths()

    # -- geometry -------------------------------------------------------------------------------
    def project_vertices(
        self, vertices: torch.Tensor, angle_index: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixel coordinates (a, V, 2) as (col, row) and the depth quantity (a, V).

        Parallel: depth = X . d, d = (sin t, -cos t, 0) the ray direction (distance along the ray).
        Cone: depth quantity = 1/lambda with X = S + lambda (D - S), lambda = axial / (SO + OD).
        """
        g = self.geometry
        cos, sin = self._cos[angle_index][:, None], self._sin[angle_index][:, None]
        x, y, z = vertices[None, :, 0], vertices[None, :, 1], vertices[None, :, 2]
        u_axis = x * cos + y * sin  # along the detector columns
        row_sp, col_sp = g.det_spacing
        if isinstance(g, Cone3D):
            sdd = g.source_origin + g.origin_detector
            axial = g.source_origin + (-x * sin + y * cos)  # distance from the source along b
            scale = sdd / axial
            u = u_axis * scale + g.axis_u()
            v = z * scale
            depth = scale  # 1 / lambda
        else:
            u = u_axis + g.axis_u()
            v = z.expand_as(u)
            depth = x * sin - y * cos
        col = u / col_sp + (self.cols - 1) / 2.0
        row = v / row_sp + (self.rows - 1) / 2.0
        return torch.stack([col, row], dim=-1), depth

    def _cone_ray_lengths(self) -> torch.Tensor:
        """|D(p) - S| per detector pixel (rows, cols): turns lambda into a distance."""
        g = self.geometry
        assert isinstance(g, Cone3D)
        row_sp, col_sp = g.det_spacing
        u = torch.tensor(g.det_col_centers(), dtype=torch.float64) - g.axis_u()
        v = torch.tensor(g.det_row_centers(), dtype=torch.float64)
        sdd = g.source_origin + g.origin_detector
        length = torch.sqrt(sdd**2 + u[None, :] ** 2 + v[:, None] ** 2)
        return length.to(self.dtype).to(self.device)

    # -- projection -----------------------------------------------------------------------------
    def __call__(
        self,
        vertices: torch.Tensor,
        faces: torch.Tensor,
        face_weights: torch.Tensor,
        topology: MeshTopology | None = None,
        angle_index: torch.Tensor | None = None,
    ) -> ProjectionOutput:
        dev = self.device
        vertices = vertices.to(device=dev, dtype=self.dtype)
        face_weights = face_weights.to(device=dev, dtype=self.dtype)
        faces = faces.to(dev).long()
        if topology is None:
            topology = MeshTopology.from_faces(faces)
        if angle_index is None:
            angle_index = torch.arange(len(self.geometry.angles), device=dev)
        angle_index = angle_index.to(dev).long()
        n_ang, n_faces = angle_index.numel(), faces.shape[0]
        ppa = self.rows * self.cols

        pix, depth = self.project_vertices(vertices, angle_index)  # (a, V, 2), (a, V)
        flat_faces = faces.reshape(-1)
        tri = pix.index_select(1, flat_faces).reshape(n_ang, n_faces, 3, 2)
        tri_dep = depth.index_select(1, flat_faces).reshape(n_ang, n_faces, 3)
        with torch.no_grad():
            frame = _FaceFrame.build(tri.detach(), self.rows, self.cols)
            per_angle = frame.count.sum(dim=1)
        chunks = _split_by_budget(per_angle.cpu().numpy(), self.max_candidates)

        parts: list[torch.Tensor] = []
        coverage = torch.zeros(n_ang * ppa, dtype=torch.int32, device=dev)
        pix_d = pix.detach()
        for lo, hi in chunks:
            out_chunk, cov_chunk = self._project_chunk(
                tri[lo:hi],
                tri_dep[lo:hi],
                pix_d[lo:hi],
                frame.slice(lo, hi),
                face_weights,
                topology,
            )
            parts.append(out_chunk)
            coverage[lo * ppa : hi * ppa] = cov_chunk
        proj = torch.cat(parts).reshape(n_ang, self.rows, self.cols)
        if self._ray_length is not None:
            proj = proj * self._ray_length[None]
        cov = coverage.reshape(n_ang, self.rows, self.cols)
        return ProjectionOutput(projections=proj, coverage=cov, broken=cov != 0)

    def _project_chunk(
        self,
        tri: torch.Tensor,
        tri_dep: torch.Tensor,
        pix_d: torch.Tensor,
        frame: _FaceFrame,
        face_weights: torch.Tensor,
        topology: MeshTopology,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        dev = self.device
        n_ang, n_faces = tri.shape[0], tri.shape[1]
        ppa = self.rows * self.cols
        with torch.no_grad():
            live = frame.count.reshape(-1) > 0
            n_live = int(live.sum())
            # Dense mode when nearly every (angle, face) covers a pixel: no compaction gathers.
            fa_all = (
                torch.arange(live.numel(), device=dev)
                if n_live > 0.75 * live.numel()
                else torch.nonzero(live).squeeze(1)
            )
        if n_live == 0:
            zero = (tri.sum() * 0 + tri_dep.sum() * 0 + face_weights.sum() * 0).expand(n_ang * ppa)
            return zero.contiguous(), torch.zeros(n_ang * ppa, dtype=torch.int32, device=dev)
        dense = fa_all.numel() == live.numel()

        with torch.no_grad():
            if dense:
                ang_of = torch.arange(n_ang, device=dev).repeat_interleave(n_faces)
                face_of = torch.arange(n_faces, device=dev).repeat(n_ang)
                sgn = torch.sign(frame.area2.reshape(-1))
                edge_sign = topology.face_edge_sign.repeat(n_ang, 1)
            else:
                ang_of = torch.div(fa_all, n_faces, rounding_mode="floor")
                face_of = fa_all - ang_of * n_faces
                sgn = torch.sign(frame.area2.reshape(-1).index_select(0, fa_all))
                edge_sign = topology.face_edge_sign.index_select(0, face_of)
            width = torch.where(frame.count > 0, frame.width, 0).reshape(-1)
            c0, r0, width, height = (
                t if dense else t.index_select(0, fa_all)
                for t in (
                    frame.cmin.reshape(-1),
                    frame.rmin.reshape(-1),
                    width,
                    frame.height.reshape(-1),
                )
            )
            # Edge functions E(p) = c*ey - r*ex + k of each face edge, computed from the edge's
            # endpoints in canonical (lo -> hi vertex index) order, so both faces of an edge get
            # the same bits. Inside means f > 0 with f = -sign(area) * sigma * E; the negation is
            # exact in floating point, so the two faces see f and -f bit for bit.
            tri_fd = tri.detach().reshape(-1, 3, 2)
            if not dense:
                tri_fd = tri_fd.index_select(0, fa_all)
            x, y = tri_fd[..., 0], tri_fd[..., 1]
            nxt = torch.tensor([1, 2, 0], device=dev)
            xn, yn = x.index_select(1, nxt), y.index_select(1, nxt)
            forward_edge = edge_sign > 0
            x_lo, x_hi = torch.where(forward_edge, x, xn), torch.where(forward_edge, xn, x)
            y_lo, y_hi = torch.where(forward_edge, y, yn), torch.where(forward_edge, yn, y)
            ex, ey = x_hi - x_lo, y_hi - y_lo
            ek = y_lo * ex - x_lo * ey
            s = -sgn[:, None] * edge_sign.to(sgn.dtype)
            n_fa = x.shape[0]
            pack = torch.empty(n_fa, 16, dtype=self.dtype, device=dev)
            pack[:, 0], pack[:, 1] = c0, r0
            pack[:, 2], pack[:, 3] = width, height
            g = pack[:, 4:13].unflatten(1, (3, 3))
            g[..., 0] = s * ey
            g[..., 1] = -(s * ex)
            g[..., 2] = s * ek
            # Top-left rule: an edge owns its boundary pixels when its inward normal
            # grad f = (g0, g1) points to +col, or exactly along +row.
            g0, g1 = g[..., 0], g[..., 1]
            pack[:, 13:16] = (g0 > 0) | ((g0 == 0) & (g1 > 0))
            base = ang_of * ppa + r0.long() * self.cols + c0.long()
            keep_fa, keep_off, pixel = _enumerate_inside(pack, width, height, base, self.cols)
            cov = torch.zeros(n_ang * ppa, dtype=torch.int32, device=dev)
            cov.index_add_(0, pixel, sgn.index_select(0, keep_fa).to(torch.int32))

        # Per-(face, angle) plane of the depth quantity over local pixel offsets (differentiable).
        tri_f = tri.reshape(-1, 3, 2)
        dep_f = tri_dep.reshape(-1, 3)
        if not dense:
            tri_f, dep_f = tri_f.index_select(0, fa_all), dep_f.index_select(0, fa_all)
        px = tri_f[..., 0] - c0[:, None]
        py = tri_f[..., 1] - r0[:, None]
        ax1, ay1 = px[:, 1] - px[:, 0], py[:, 1] - py[:, 0]
        ax2, ay2 = px[:, 2] - px[:, 0], py[:, 2] - py[:, 0]
        dt1, dt2 = dep_f[:, 1] - dep_f[:, 0], dep_f[:, 2] - dep_f[:, 0]
        det = ax1 * ay2 - ax2 * ay1
        det = torch.where(det.abs() > _EDGE_ON_AREA, det, torch.full_like(det, _EDGE_ON_AREA))
        a = (dt1 * ay2 - dt2 * ay1) / det
        b = (ax1 * dt2 - ax2 * dt1) / det
        e0 = dep_f[:, 0] - a * px[:, 0] - b * py[:, 0]
        coef = torch.stack([e0, a, b], dim=1)
        # sign(n . ray): parallel rays run along u x v, cone rays from the source against it.
        facing = sgn if not self.cone else -sgn
        weight = face_weights.index_select(0, face_of) * facing
        out = _Accumulate.apply(coef, weight, keep_fa, keep_off, pixel, n_ang * ppa, self.cone)
        return out, cov


@dataclass(frozen=True)
class _FaceFrame:
    """Per (angle, face): doubled signed projected area and bounding box of pixel centres."""

    area2: torch.Tensor
    cmin: torch.Tensor
    rmin: torch.Tensor
    width: torch.Tensor
    height: torch.Tensor
    count: torch.Tensor  # candidates (0 for edge-on faces)

    @staticmethod
    def build(tri: torch.Tensor, rows: int, cols: int) -> _FaceFrame:
        x0, x1, x2 = tri[..., 0, 0], tri[..., 1, 0], tri[..., 2, 0]
        y0, y1, y2 = tri[..., 0, 1], tri[..., 1, 1], tri[..., 2, 1]
        area2 = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        cmin = torch.ceil(torch.minimum(torch.minimum(x0, x1), x2)).clamp_(min=0)
        cmax = torch.floor(torch.maximum(torch.maximum(x0, x1), x2)).clamp_(max=cols - 1)
        rmin = torch.ceil(torch.minimum(torch.minimum(y0, y1), y2)).clamp_(min=0)
        rmax = torch.floor(torch.maximum(torch.maximum(y0, y1), y2)).clamp_(max=rows - 1)
        width = (cmax - cmin + 1).clamp_(min=0).to(torch.int32)
        height = (rmax - rmin + 1).clamp_(min=0).to(torch.int32)
        count = torch.where(area2.abs() > _EDGE_ON_AREA, width * height, 0)
        return _FaceFrame(area2, cmin, rmin, width, height, count)

    def slice(self, lo: int, hi: int) -> _FaceFrame:
        return _FaceFrame(
            *(
                t[lo:hi]
                for t in (self.area2, self.cmin, self.rmin, self.width, self.height, self.count)
            )
        )


# Bounding-box sides are padded up to one of these so that (face, angle) pairs are processed in a
# few dense groups (a stencil of pixel offsets broadcast against the group) instead of one ragged
# list: no per-candidate gathers or integer division.
_SIDE_BUCKETS = (
    1,
    2,
    3,
    4,
    6,
    8,
    12,
    16,
    24,
    32,
    48,
    64,
    96,
    128,
    192,
    256,
    384,
    512,
    1024,
    2048,
    4096,
)


@functools.cache
def _bucket_lookup(device: torch.device) -> torch.Tensor:
    """Index of the smallest bucket >= side, for every side 0..max bucket."""
    buckets = torch.tensor(_SIDE_BUCKETS)
    return torch.searchsorted(buckets, torch.arange(_SIDE_BUCKETS[-1] + 1)).to(device)


def _enumerate_inside(
    pack: torch.Tensor, width: torch.Tensor, height: torch.Tensor, base: torch.Tensor, cols: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pixel centres inside each triangle: (fa index (N,), offsets (N, 2) as (dc, dr), pixel (N,)).

    ``pack`` rows: c0, r0, width, height, then three edge functions f_e(c, r) = g0 c + g1 r + g2
    (> 0 inside), then three ownership flags (f_e == 0 counts where set: the top-left rule).
    ``base`` is the flat output index of each box's corner (c0, r0).
    """
    dev, dtype = pack.device, pack.dtype
    nb = len(_SIDE_BUCKETS)
    lookup = _bucket_lookup(dev)
    bi = lookup[width.clamp(max=_SIDE_BUCKETS[-1]).long()]
    bj = lookup[height.clamp(max=_SIDE_BUCKETS[-1]).long()]
    key = bi * nb + bj
    present = torch.nonzero(torch.bincount(key, minlength=nb * nb)).squeeze(1).tolist()
    fa_parts: list[torch.Tensor] = []
    off_parts: list[torch.Tensor] = []
    pix_parts: list[torch.Tensor] = []
    for k in present:
        idx = (
            torch.nonzero(key == k).squeeze(1)
            if len(present) > 1
            else torch.arange(key.numel(), device=dev)
        )
        gw, gh = _SIDE_BUCKETS[k // nb], _SIDE_BUCKETS[k % nb]
        dc = torch.arange(gw, device=dev, dtype=dtype).repeat(gh)
        dr = torch.arange(gh, device=dev, dtype=dtype).repeat_interleave(gw)
        p = pack.index_select(0, idx)
        col = p[:, 0:1] + dc
        row = p[:, 1:2] + dr
        inside = (dc < p[:, 2:3]) & (dr < p[:, 3:4])
        for e in range(3):
            g = p[:, 4 + 3 * e : 7 + 3 * e]
            f = col * g[:, 0:1] + row * g[:, 1:2] + g[:, 2:3]
            inside &= (f > 0) | ((f == 0) & (p[:, 13 + e : 14 + e] > 0))
        gi, si = torch.nonzero(inside, as_tuple=True)
        fa_parts.append(idx.index_select(0, gi))
        off = torch.stack([dc, dr], dim=1)
        off_parts.append(off.index_select(0, si))
        lin = (dr.long() * cols + dc.long()).index_select(0, si)
        pix_parts.append(base.index_select(0, idx).index_select(0, gi) + lin)
    return torch.cat(fa_parts), torch.cat(off_parts), torch.cat(pix_parts)


def _split_by_budget(per_angle: np.ndarray, budget: int) -> list[tuple[int, int]]:
    """Consecutive angle ranges whose candidate counts stay under ``budget`` (at least one angle)."""
    chunks: list[tuple[int, int]] = []
    lo, acc = 0, 0
    for i, n in enumerate(per_angle.tolist()):
        if i > lo and acc + n > budget:
            chunks.append((lo, i))
            lo, acc = i, 0
        acc += n
    chunks.append((lo, len(per_angle)))
    return chunks


def face_weights_from_labels(face_labels: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
    """mu_inside - mu_outside per face (eq. 6): ``face_labels`` (F, 2) = (inside, outside) label,
    ``mu`` (labels,) with mu[0] the background (usually 0)."""
    return mu[face_labels[:, 0]] - mu[face_labels[:, 1]]


def detector_pixel_area(geometry: Parallel3D | Cone3D) -> float:
    """Area of one detector pixel in the geometry's units squared."""
    return float(math.prod(geometry.det_spacing))
