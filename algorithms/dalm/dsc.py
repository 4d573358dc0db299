"""Deformable simplicial complex in 2D (paper A §III-D, thesis §3.2), reimplemented from its description.

The mesh is the ALM's triangulation of the whole domain. ``deform`` moves interface vertices
towards their destinations, each move clamped to at most half the way to the line of any link
edge so no triangle inverts (moves are sequential, so every clamp sees its neighbours' current
positions), then ``fix`` improves the mesh without touching the interface (Laplacian smoothing of
non-interface vertices, min-angle edge flips of non-interface edges) and collapses degenerate
edges and faces. Collapses only delete triangles, never relabel one, so labels stay exact; when
two fronts meet, the thin band between them degenerates, is collapsed, and the remaining
triangles' shared edges stop being interface: this is where regions merge, split and open holes.
``resize`` splits long edges and big faces and collapses short non-interface edges, keeping the
average edge length near l1. Local operations are numba kernels run in conflict-free batches;
adjacency is rebuilt with numpy between batches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from algorithms.dalm.alm import ALM, boundary_mask

MIN_ANGLE = np.deg2rad(10.0)
DEG_ANGLE = np.deg2rad(2.0)
FLIP_ANGLE = np.deg2rad(30.0)  # pairs of triangles both better than this are left alone


@dataclass(frozen=True)
class DSCParams:
    """Thresholds relative to the target edge length L (= l1) and A = sqrt(3)/4 L^2 (DSC defaults)."""

    edge_length: float = 4.0
    passes: int = 3  # move/fix rounds per deformation; what is left is recomputed next iteration
    resize_every: int = 5  # resize after every n-th deformation
    long_edge: float = 2.0
    short_edge: float = 0.5
    degenerate_edge: float = 0.1
    large_area: float = 5.0
    degenerate_area: float = 0.04
    smoothing_rounds: int = 1

    @property
    def area(self) -> float:
        return np.sqrt(3.0) / 4.0 * self.edge_length**2


@dataclass
class Topology:
    """Adjacency derived from the triangles: neighbour across edge j (T[t,j] -> T[t,(j+1)%3]),
    vertex stars (CSR), boundary / interface / junction vertex masks."""

    neighbours: np.ndarray
    star_ptr: np.ndarray
    star_idx: np.ndarray
    boundary: np.ndarray
    interface: np.ndarray
    junction: np.ndarray


def build_topology(alm: ALM) -> Topology:
    tris, labels = alm.triangles, alm.labels
    n_vert = len(alm.vertices)
    neighbours, star_ptr, star_idx = _topology_kernel(tris, n_vert)
    boundary = boundary_mask(alm.vertices, alm.half_extent)
    count, n_labels_around = _interface_counts(tris, labels, neighbours, star_ptr, star_idx)
    interface = count > 0
    # a junction has more than two interface edges or more than two labels around it
    junction = (count > 2) | (n_labels_around > 2)
    return Topology(neighbours, star_ptr, star_idx, boundary, interface, junction)


@numba.njit(cache=True)
def _topology_kernel(triangles, n_vert):  # noqa: ANN001
    """Vertex stars by counting sort, then each edge's twin found in the star of its end."""
    n_tri = triangles.shape[0]
    star_ptr = np.zeros(n_vert + 1, dtype=np.int64)
    for t in range(n_tri):
        for j in range(3):
            star_ptr[triangles[t, j] + 1] += 1
    for v in range(n_vert):
        star_ptr[v + 1] += star_ptr[v]
    fill = star_ptr[:-1].copy()
    star_idx = np.empty(3 * n_tri, dtype=np.int64)
    for t in range(n_tri):
        for j in range(3):
            v = triangles[t, j]
            star_idx[fill[v]] = t
            fill[v] += 1
    neighbours = np.full((n_tri, 3), -1, dtype=np.int64)
    for t in range(n_tri):
        for j in range(3):
            a = triangles[t, j]
            b = triangles[t, (j + 1) % 3]
            for p in range(star_ptr[b], star_ptr[b + 1]):
                u = star_idx[p]
                if u == t:
                    continue
                for k in range(3):
                    if triangles[u, k] == b and triangles[u, (k + 1) % 3] == a:
                        neighbours[t, j] = u
    return neighbours, star_ptr, star_idx


@numba.njit(cache=True)
def _interface_counts(triangles, labels, neighbours, star_ptr, star_idx):  # noqa: ANN001
    """Interface edges at each vertex (inside the domain) and distinct labels around it."""
    n_vert = star_ptr.shape[0] - 1
    count = np.zeros(n_vert, dtype=np.int64)
    for t in range(triangles.shape[0]):
        for j in range(3):
            u = neighbours[t, j]
            if u > t and labels[u] != labels[t]:
                count[triangles[t, j]] += 1
                count[triangles[t, (j + 1) % 3]] += 1
    return count, _labels_around(star_ptr, star_idx, labels)


@numba.njit(cache=True)
def _labels_around(star_ptr, star_idx, labels):  # noqa: ANN001
    n_vert = star_ptr.shape[0] - 1
    out = np.zeros(n_vert, dtype=np.int64)
    seen = np.empty(64, dtype=np.int64)
    for v in range(n_vert):
        n = 0
        for p in range(star_ptr[v], star_ptr[v + 1]):
            lab = labels[star_idx[p]]
            new = True
            for q in range(n):
                if seen[q] == lab:
                    new = False
                    break
            if new and n < 64:
                seen[n] = lab
                n += 1
        out[v] = n
    return out


@numba.njit(cache=True)
def _area2(ax, ay, bx, by, cx, cy):  # noqa: ANN001
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


@numba.njit(cache=True)
def _min_angle(ax, ay, bx, by, cx, cy):  # noqa: ANN001
    """Smallest interior angle (radians) of a triangle; 0 when degenerate."""
    la = np.hypot(bx - cx, by - cy)
    lb = np.hypot(ax - cx, ay - cy)
    lc = np.hypot(ax - bx, ay - by)
    if la * lb * lc == 0.0:
        return 0.0
    # the smallest angle faces the shortest side
    area2 = abs(_area2(ax, ay, bx, by, cx, cy))
    if la <= lb and la <= lc:
        return np.arctan2(area2, (lb * lb + lc * lc - la * la) / 2.0)
    if lb <= la and lb <= lc:
        return np.arctan2(area2, (la * la + lc * lc - lb * lb) / 2.0)
    return np.arctan2(area2, (la * la + lb * lb - lc * lc) / 2.0)


@numba.njit(cache=True)
def _max_step(vertices, triangles, star_ptr, star_idx, v, dx, dy):  # noqa: ANN001
    """Largest fraction of (dx, dy) vertex v may move: half the way to where a triangle of its star
    would reach zero area (2A(t) = 2A0 - t cross(d, b - a) for the triangle (v, a, b))."""
    step = 1.0
    for p in range(star_ptr[v], star_ptr[v + 1]):
        tri = star_idx[p]
        j = 0
        while triangles[tri, j] != v:
            j += 1
        a = triangles[tri, (j + 1) % 3]
        b = triangles[tri, (j + 2) % 3]
        vx, vy = vertices[v, 0], vertices[v, 1]
        area2 = _area2(vx, vy, vertices[a, 0], vertices[a, 1], vertices[b, 0], vertices[b, 1])
        rate = dx * (vertices[b, 1] - vertices[a, 1]) - dy * (vertices[b, 0] - vertices[a, 0])
        if rate > 0.0:
            step = min(step, 0.5 * area2 / rate)
    return max(step, 0.0)


@numba.njit(cache=True)
def _move_kernel(vertices, triangles, star_ptr, star_idx, movers, disp):  # noqa: ANN001
    """Move vertices one at a time by their clamped displacement; ``disp`` keeps what is left."""
    for q in range(movers.shape[0]):
        v = movers[q]
        dx, dy = disp[q, 0], disp[q, 1]
        if dx == 0.0 and dy == 0.0:
            continue
        step = _max_step(vertices, triangles, star_ptr, star_idx, v, dx, dy)
        vertices[v, 0] += step * dx
        vertices[v, 1] += step * dy
        disp[q, 0] = (1.0 - step) * dx
        disp[q, 1] = (1.0 - step) * dy


@numba.njit(cache=True)
def _smooth_kernel(vertices, triangles, star_ptr, star_idx, free):  # noqa: ANN001
    """Laplacian smoothing of the free (non-interface, interior) vertices, clamped like a move."""
    for v in range(free.shape[0]):
        if not free[v]:
            continue
        sx = 0.0
        sy = 0.0
        n = 0
        for p in range(star_ptr[v], star_ptr[v + 1]):
            tri = star_idx[p]
            for j in range(3):
                w = triangles[tri, j]
                if w != v:
                    sx += vertices[w, 0]
                    sy += vertices[w, 1]
                    n += 1
        if n == 0:
            continue
        dx = sx / n - vertices[v, 0]
        dy = sy / n - vertices[v, 1]
        step = _max_step(vertices, triangles, star_ptr, star_idx, v, dx, dy)
        vertices[v, 0] += step * dx
        vertices[v, 1] += step * dy


@numba.njit(cache=True)
def _flip_kernel(vertices, triangles, labels, neighbours, valence, boundary, quality, good):  # noqa: ANN001
    """Flip non-interface edges whose flip raises the smaller minimum angle of the two triangles
    (convex quads only, no interior vertex left with fewer than 3 triangles)."""
    n_tri = triangles.shape[0]
    touched = np.zeros(n_tri, dtype=np.bool_)
    flips = 0
    for t in range(n_tri):
        if touched[t]:
            continue
        for j in range(3):
            u = neighbours[t, j]
            if u < 0 or u < t or touched[u] or touched[t] or labels[u] != labels[t]:
                continue
            if quality[t] > good and quality[u] > good:
                continue
            a = triangles[t, j]
            b = triangles[t, (j + 1) % 3]
            c = triangles[t, (j + 2) % 3]
            d = -1
            for k in range(3):
                w = triangles[u, k]
                if w != a and w != b:
                    d = w
            if d < 0 or d == c:
                continue
            if (not boundary[a] and valence[a] <= 3) or (not boundary[b] and valence[b] <= 3):
                continue
            ax, ay = vertices[a, 0], vertices[a, 1]
            bx, by = vertices[b, 0], vertices[b, 1]
            cx, cy = vertices[c, 0], vertices[c, 1]
            dx, dy = vertices[d, 0], vertices[d, 1]
            if _area2(ax, ay, dx, dy, cx, cy) <= 0.0 or _area2(dx, dy, bx, by, cx, cy) <= 0.0:
                continue
            before = min(_min_angle(ax, ay, bx, by, cx, cy), _min_angle(bx, by, ax, ay, dx, dy))
            after = min(_min_angle(ax, ay, dx, dy, cx, cy), _min_angle(dx, dy, bx, by, cx, cy))
            if after <= before + 1e-6:
                continue
            triangles[t, 0], triangles[t, 1], triangles[t, 2] = a, d, c
            triangles[u, 0], triangles[u, 1], triangles[u, 2] = d, b, c
            valence[a] -= 1
            valence[b] -= 1
            valence[c] += 1
            valence[d] += 1
            touched[t] = True
            touched[u] = True
            flips += 1
    return flips


@numba.njit(cache=True)
def _vertex_ring(triangles, star_ptr, star_idx, v, out):  # noqa: ANN001, ANN201
    """The distinct neighbours of vertex ``v`` written into ``out``; returns their count."""
    n = 0
    for p in range(star_ptr[v], star_ptr[v + 1]):
        for k in range(3):
            w = triangles[star_idx[p], k]
            if w != v:
                dup = False
                for r in range(n):
                    if out[r] == w:
                        dup = True
                if not dup and n < out.shape[0]:
                    out[n] = w
                    n += 1
    return n


@numba.njit(cache=True)
def _collapse_kernel(
    vertices, triangles, star_ptr, star_idx, boundary, interface, junction, cand_t, cand_j, max_len
):  # noqa: ANN001
    """Collapse candidate edges (triangle, local edge) one conflict-free batch at a time.

    The kept end or the midpoint is chosen by the best resulting minimum angle; rejected when a
    triangle would flip, the link condition fails, or quality would not improve. Interface and
    boundary vertices stay where they are when the other end is free; deleted triangles get -1.
    ``max_len`` < 0 means any length (degenerate faces)."""
    n_tri = triangles.shape[0]
    touched_t = np.zeros(n_tri, dtype=np.bool_)
    touched_v = np.zeros(vertices.shape[0], dtype=np.bool_)
    n_done = 0
    nb_a = np.empty(256, dtype=np.int64)
    nb_b = np.empty(256, dtype=np.int64)
    for q in range(cand_t.shape[0]):
        t = cand_t[q]
        if touched_t[t] or triangles[t, 0] < 0:
            continue
        a = triangles[t, cand_j[q]]
        b = triangles[t, (cand_j[q] + 1) % 3]
        if touched_v[a] or touched_v[b]:
            continue
        if boundary[a] and boundary[b]:
            continue
        # every triangle around a or b must be untouched
        ok = True
        for v in (a, b):
            for p in range(star_ptr[v], star_ptr[v + 1]):
                if touched_t[star_idx[p]]:
                    ok = False
        if not ok:
            continue
        # link condition: common neighbours of a and b are exactly the apexes of the shared faces
        na = _vertex_ring(triangles, star_ptr, star_idx, a, nb_a)
        nb = _vertex_ring(triangles, star_ptr, star_idx, b, nb_b)
        common = 0
        for r in range(na):
            if nb_a[r] == b:
                continue
            for s in range(nb):
                if nb_b[s] == nb_a[r]:
                    common += 1
        shared = 0
        for p in range(star_ptr[a], star_ptr[a + 1]):
            tri = star_idx[p]
            if triangles[tri, 0] == b or triangles[tri, 1] == b or triangles[tri, 2] == b:
                shared += 1
        if common != shared:
            continue
        # where may the merged vertex go?
        ax, ay = vertices[a, 0], vertices[a, 1]
        bx, by = vertices[b, 0], vertices[b, 1]
        if max_len > 0.0 and np.hypot(ax - bx, ay - by) >= max_len:
            continue
        allow_a = True
        allow_b = True
        allow_mid = True
        if boundary[a]:
            allow_b = False
            allow_mid = False
        elif boundary[b]:
            allow_a = False
            allow_mid = False
        elif (junction[a] and not junction[b]) or (interface[a] and not interface[b]):
            allow_b = False
            allow_mid = False
        elif (junction[b] and not junction[a]) or (interface[b] and not interface[a]):
            allow_a = False
            allow_mid = False
        old_q = 10.0
        for v in (a, b):
            for p in range(star_ptr[v], star_ptr[v + 1]):
                tri = star_idx[p]
                i0, i1, i2 = triangles[tri, 0], triangles[tri, 1], triangles[tri, 2]
                old_q = min(
                    old_q,
                    _min_angle(
                        vertices[i0, 0],
                        vertices[i0, 1],
                        vertices[i1, 0],
                        vertices[i1, 1],
                        vertices[i2, 0],
                        vertices[i2, 1],
                    ),
                )
        best_q = -1.0
        best_x = 0.0
        best_y = 0.0
        for option in range(3):
            if option == 0 and not allow_a:
                continue
            if option == 1 and not allow_b:
                continue
            if option == 2 and not allow_mid:
                continue
            if option == 0:
                px, py = ax, ay
            elif option == 1:
                px, py = bx, by
            else:
                px, py = 0.5 * (ax + bx), 0.5 * (ay + by)
            quality = 10.0
            valid = True
            for v in (a, b):
                for p in range(star_ptr[v], star_ptr[v + 1]):
                    tri = star_idx[p]
                    has_a = (
                        triangles[tri, 0] == a or triangles[tri, 1] == a or triangles[tri, 2] == a
                    )
                    has_b = (
                        triangles[tri, 0] == b or triangles[tri, 1] == b or triangles[tri, 2] == b
                    )
                    if has_a and has_b:
                        continue
                    if v == b and has_a:
                        continue
                    xs = np.empty(3)
                    ys = np.empty(3)
                    for k in range(3):
                        w = triangles[tri, k]
                        if w == a or w == b:
                            xs[k], ys[k] = px, py
                        else:
                            xs[k], ys[k] = vertices[w, 0], vertices[w, 1]
                    if _area2(xs[0], ys[0], xs[1], ys[1], xs[2], ys[2]) <= 1e-12:
                        valid = False
                    quality = min(quality, _min_angle(xs[0], ys[0], xs[1], ys[1], xs[2], ys[2]))
            if valid and quality > best_q:
                best_q = quality
                best_x, best_y = px, py
        if best_q <= min(old_q, 0.1745):
            continue
        # apply: delete the shared faces, rename b to a elsewhere, move a
        for v in (a, b):
            for p in range(star_ptr[v], star_ptr[v + 1]):
                tri = star_idx[p]
                touched_t[tri] = True
                has_a = triangles[tri, 0] == a or triangles[tri, 1] == a or triangles[tri, 2] == a
                has_b = triangles[tri, 0] == b or triangles[tri, 1] == b or triangles[tri, 2] == b
                if has_a and has_b:
                    triangles[tri, 0] = -1
                    triangles[tri, 1] = -1
                    triangles[tri, 2] = -1
                elif has_b:
                    for k in range(3):
                        if triangles[tri, k] == b:
                            triangles[tri, k] = a
        vertices[a, 0] = best_x
        vertices[a, 1] = best_y
        touched_v[a] = True
        touched_v[b] = True
        n_done += 1
    return n_done


@numba.njit(cache=True)
def _split_kernel(vertices, triangles, labels, neighbours, cand_t, cand_j, n_vert, n_tri):  # noqa: ANN001
    """Split candidate edges at their midpoints (arrays have spare capacity past n_vert / n_tri)."""
    touched = np.zeros(triangles.shape[0], dtype=np.bool_)
    for q in range(cand_t.shape[0]):
        t = cand_t[q]
        j = cand_j[q]
        u = neighbours[t, j]
        if touched[t] or (u >= 0 and touched[u]):
            continue
        if n_vert >= vertices.shape[0] or n_tri + 2 > triangles.shape[0]:
            break
        a = triangles[t, j]
        b = triangles[t, (j + 1) % 3]
        c = triangles[t, (j + 2) % 3]
        m = n_vert
        vertices[m, 0] = 0.5 * (vertices[a, 0] + vertices[b, 0])
        vertices[m, 1] = 0.5 * (vertices[a, 1] + vertices[b, 1])
        n_vert += 1
        triangles[t, 0], triangles[t, 1], triangles[t, 2] = a, m, c
        triangles[n_tri, 0], triangles[n_tri, 1], triangles[n_tri, 2] = m, b, c
        labels[n_tri] = labels[t]
        touched[t] = True
        n_tri += 1
        if u >= 0:
            d = -1
            for k in range(3):
                w = triangles[u, k]
                if w != a and w != b:
                    d = w
            triangles[u, 0], triangles[u, 1], triangles[u, 2] = b, m, d
            triangles[n_tri, 0], triangles[n_tri, 1], triangles[n_tri, 2] = m, a, d
            labels[n_tri] = labels[u]
            touched[u] = True
            n_tri += 1
    return n_vert, n_tri


@numba.njit(cache=True)
def _quality_kernel(vertices, triangles):  # noqa: ANN001
    n_tri = triangles.shape[0]
    lengths = np.empty((n_tri, 3))
    angles = np.empty(n_tri)
    for t in range(n_tri):
        a = triangles[t, 0]
        b = triangles[t, 1]
        c = triangles[t, 2]
        ax, ay = vertices[a, 0], vertices[a, 1]
        bx, by = vertices[b, 0], vertices[b, 1]
        cx, cy = vertices[c, 0], vertices[c, 1]
        lengths[t, 0] = np.hypot(bx - ax, by - ay)
        lengths[t, 1] = np.hypot(cx - bx, cy - by)
        lengths[t, 2] = np.hypot(ax - cx, ay - cy)
        if _area2(ax, ay, bx, by, cx, cy) <= 0.0:
            angles[t] = 0.0
        else:
            angles[t] = _min_angle(ax, ay, bx, by, cx, cy)
    return lengths, angles


def _edge_lengths(alm: ALM) -> np.ndarray:
    """Length of edge j of every triangle, shape (F, 3)."""
    return _quality_kernel(alm.vertices, alm.triangles)[0]


def _min_angles(alm: ALM) -> np.ndarray:
    """Smallest angle of every triangle (0 for inverted ones), shape (F,)."""
    return _quality_kernel(alm.vertices, alm.triangles)[1]


def compact(alm: ALM, payload: np.ndarray | None = None) -> np.ndarray | None:
    """Drop deleted triangles (-1) and vertices no triangle uses; renumber in place. ``payload``
    (per-vertex rows) is renumbered the same way and returned."""
    keep = alm.triangles[:, 0] >= 0
    tris = alm.triangles[keep]
    alm.labels = np.ascontiguousarray(alm.labels[keep])
    used = np.zeros(len(alm.vertices), dtype=bool)
    used[tris.ravel()] = True
    remap = np.cumsum(used) - 1
    alm.vertices = np.ascontiguousarray(alm.vertices[used])
    alm.triangles = np.ascontiguousarray(remap[tris])
    return None if payload is None else payload[used]


def smooth(alm: ALM, topo: Topology, rounds: int = 1) -> None:
    free = ~(topo.boundary | topo.interface)
    for _ in range(rounds):
        _smooth_kernel(alm.vertices, alm.triangles, topo.star_ptr, topo.star_idx, free)


def flip_edges(alm: ALM, sweeps: int = 3) -> int:
    total = 0
    for _ in range(sweeps):
        topo = build_topology(alm)
        valence = np.diff(topo.star_ptr).astype(np.int64)
        n = _flip_kernel(
            alm.vertices,
            alm.triangles,
            alm.labels,
            topo.neighbours,
            valence,
            topo.boundary,
            _min_angles(alm),
            FLIP_ANGLE,
        )
        total += n
        if n == 0:
            break
    return total


def _collapse_shortest_first(
    alm: ALM,
    topo: Topology,
    t_idx: np.ndarray,
    j_idx: np.ndarray,
    lengths: np.ndarray,
    max_length: float,
) -> int:
    """Collapse the candidate edges (triangle, local edge) shortest first; returns how many."""
    order = np.argsort(lengths[t_idx, j_idx], kind="stable")
    return int(
        _collapse_kernel(
            alm.vertices,
            alm.triangles,
            topo.star_ptr,
            topo.star_idx,
            topo.boundary,
            topo.interface,
            topo.junction,
            t_idx[order].astype(np.int64),
            j_idx[order].astype(np.int64),
            max_length,
        )
    )


def collapse_degenerate(
    alm: ALM, params: DSCParams, payload: np.ndarray | None = None, rounds: int = 4
) -> tuple[int, np.ndarray | None]:
    """Collapse edges shorter than 0.1 L and faces with an angle under 2 deg or area under 0.04 A."""
    total = 0
    for _ in range(rounds):
        lengths, angles = _quality_kernel(alm.vertices, alm.triangles)
        bad_face = (angles < DEG_ANGLE) | (alm.areas() < params.degenerate_area * params.area)
        short = lengths < params.degenerate_edge * params.edge_length
        t_idx, j_idx = np.nonzero(short | bad_face[:, None])
        if len(t_idx) == 0:
            break
        topo = build_topology(alm)
        n = _collapse_shortest_first(alm, topo, t_idx, j_idx, lengths, -1.0)
        if n == 0:
            break
        payload = compact(alm, payload)
        flip_edges(alm, sweeps=1)
        total += n
    return total, payload


def fix(alm: ALM, params: DSCParams, payload: np.ndarray | None = None) -> np.ndarray | None:
    """Smooth, flip, collapse degenerate elements, smooth again (the DSC 'fix' step)."""
    smooth(alm, build_topology(alm), params.smoothing_rounds)
    flip_edges(alm)
    _n, payload = collapse_degenerate(alm, params, payload)
    smooth(alm, build_topology(alm), params.smoothing_rounds)
    return payload


def resize(alm: ALM, params: DSCParams) -> None:
    """Split edges longer than 2 L (and the longest edge of faces above 5 A); collapse
    non-interface edges shorter than 0.5 L with a free end."""
    lengths = _edge_lengths(alm)
    big = alm.areas() > params.large_area * params.area
    cand = lengths > params.long_edge * params.edge_length
    longest = np.argmax(lengths, axis=1)
    cand[big, longest[big]] = True
    t_idx, j_idx = np.nonzero(cand)
    if len(t_idx):
        order = np.argsort(-lengths[t_idx, j_idx], kind="stable")
        topo = build_topology(alm)
        n_vert, n_tri = len(alm.vertices), len(alm.triangles)
        extra = len(t_idx) + 2
        vertices = np.concatenate([alm.vertices, np.zeros((extra, 2))])
        triangles = np.concatenate([alm.triangles, np.zeros((2 * extra, 3), dtype=np.int64)])
        labels = np.concatenate([alm.labels, np.zeros(2 * extra, dtype=np.int64)])
        n_vert, n_tri = _split_kernel(
            vertices,
            triangles,
            labels,
            topo.neighbours,
            t_idx[order].astype(np.int64),
            j_idx[order].astype(np.int64),
            n_vert,
            n_tri,
        )
        alm.vertices = np.ascontiguousarray(vertices[:n_vert])
        alm.triangles = np.ascontiguousarray(triangles[:n_tri])
        alm.labels = np.ascontiguousarray(labels[:n_tri])
    # coarsen: short edges with at least one free (non-interface, interior) end
    lengths = _edge_lengths(alm)
    topo = build_topology(alm)
    free = ~(topo.boundary | topo.interface)
    cand = (lengths < params.short_edge * params.edge_length) & (
        free[alm.triangles] | free[alm.triangles[:, [1, 2, 0]]]
    )
    t_idx, j_idx = np.nonzero(cand)
    if len(t_idx):
        n = _collapse_shortest_first(
            alm, topo, t_idx, j_idx, lengths, params.short_edge * params.edge_length
        )
        if n:
            compact(alm)
    flip_edges(alm, sweeps=2)


def deform(
    alm: ALM,
    movers: np.ndarray,
    displacement: np.ndarray,
    params: DSCParams,
    resize_mesh: bool = True,
) -> float:
    """Move vertices ``movers`` by ``displacement`` (K, 2) without inverting any triangle, fixing
    the mesh after every pass (up to ``params.passes``), then resize. Returns the fraction of the
    displacement left unreached. What is left of each vertex's displacement travels with it
    through the renumbering of collapses."""
    remaining = np.zeros((len(alm.vertices), 2))
    if len(movers):
        remaining[movers] = displacement
    total = float(np.abs(remaining).sum()) or 1.0
    for _ in range(params.passes):
        topo = build_topology(alm)
        idx = np.nonzero(np.any(remaining != 0.0, axis=1) & ~topo.boundary)[0]
        if len(idx) == 0:
            break
        disp = np.ascontiguousarray(remaining[idx])
        _move_kernel(
            alm.vertices, alm.triangles, topo.star_ptr, topo.star_idx, idx.astype(np.int64), disp
        )
        remaining[idx] = disp
        # what is left below 5% of an edge is dropped: the next iteration recomputes it anyway
        remaining[np.abs(remaining).sum(axis=1) < 0.05 * params.edge_length] = 0.0
        if float(np.abs(remaining).sum()) < 0.1 * total:
            break
        # blocked vertices: improve the mesh around them, then try again
        out = fix(alm, params, remaining)
        assert out is not None
        remaining = out
    fix(alm, params)
    left = float(np.abs(remaining).sum()) / total
    if resize_mesh:
        resize(alm, params)
    return left


def check_invariants(alm: ALM) -> list[str]:
    """Violations of the mesh invariants (empty when valid): positive areas, every triangle a valid
    label, a manifold edge set (each edge in at most two faces, each inner edge twice with
    opposite orientations), the domain covered exactly once (areas sum to its area)."""
    problems = []
    areas = alm.areas()
    if np.any(areas <= 0):
        problems.append(f"{int(np.sum(areas <= 0))} inverted or zero-area triangles")
    if np.any(alm.labels < 0) or np.any(alm.labels >= alm.num_labels):
        problems.append("labels outside [0, M)")
    if alm.triangles.min() < 0 or alm.triangles.max() >= len(alm.vertices):
        problems.append("triangle indices out of range")
    half = np.concatenate(
        [alm.triangles[:, [0, 1]], alm.triangles[:, [1, 2]], alm.triangles[:, [2, 0]]]
    )
    directed = {tuple(e) for e in half.tolist()}
    if len(directed) != len(half):
        problems.append("a directed edge appears twice (non-manifold or folded)")
    hx, hy = alm.half_extent
    if abs(areas.sum() - 4 * hx * hy) > 1e-6 * 4 * hx * hy:
        problems.append(
            f"areas sum to {areas.sum():.6g}, domain is {4 * hx * hy:.6g} (overlap or hole)"
        )
    n_boundary_half = sum(1 for a, b in half.tolist() if (b, a) not in directed)
    bmask = alm.boundary_vertices()
    open_edges = [(a, b) for a, b in half.tolist() if (b, a) not in directed]
    if any(not (bmask[a] and bmask[b]) for a, b in open_edges):
        problems.append(
            f"{n_boundary_half} open edges, some inside the domain (a hole in the mesh)"
        )
    return problems
