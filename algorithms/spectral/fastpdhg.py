"""Fused CPU kernels for the joint spectral PDHG: one pass per operator block, bins innermost.

The generic engine (``algorithms.recon.pdhg``) keeps u as (bins, ny, nx) and spends most of an
iteration in elementwise passes and layout copies around the sparse products. Here u is
(ny, nx, bins) (pixel-major, the layout the CSR system matrix multiplies without a transpose),
and each PDHG half-step is one numba kernel:

- data dual: q+ = (q + s_r (A ubar - p)) / (1 + s_r / lam), with A ubar gathered row by row
  (all bins of a ray in one pass over its matrix row: an SpMM with a (pixels x bins) matrix);
- regulariser dual: r+ = proj(r + s_2 D ubar), D ubar computed in place from the stencil and
  the projection (l1 ball over bins per pixel and direction, 2 x N spectral-norm ball, or the
  per-bin l2 ball) done per pixel while its 2 x bins values are in registers;
- primal: u+ = max(0, u - t_j (A^T q+ + D^T r+)), ubar = 2 u+ - u.

The relative primal and dual residuals (the engine's definitions, weighted by the diagonal
steps) are accumulated inside the same passes, so stopping costs no extra operator products.
"""

from __future__ import annotations

import math

import numba
import numpy as np

METHOD_CODES = {"linf_vtv": 0, "tnv": 1, "tv": 2}


@numba.njit(cache=True, fastmath=True)
def _project_l1(v: np.ndarray, radius: float) -> None:
    """In place: v (bins,) onto {||v||_1 <= radius} (Michelot: exact in at most bins passes)."""
    n = v.shape[0]
    s = 0.0
    for k in range(n):
        s += abs(v[k])
    if s <= radius:
        return
    t = (s - radius) / n
    count = n
    for _ in range(n):
        c = 0
        tot = 0.0
        for k in range(n):
            a = abs(v[k])
            if a > t:
                c += 1
                tot += a
        t = (tot - radius) / max(c, 1)
        if c == count:
            break
        count = c
    for k in range(n):
        a = abs(v[k]) - t
        if a <= 0.0:
            v[k] = 0.0
        elif v[k] < 0.0:
            v[k] = -a
        else:
            v[k] = a


@numba.njit(cache=True, fastmath=True)
def _project_spectral(vy: np.ndarray, vx: np.ndarray, radius: float) -> None:
    """In place: the 2 x bins matrix [vy; vx] onto {||J||_2 <= radius} (closed-form 2 x 2 Gram)."""
    n = vy.shape[0]
    a = 0.0
    d = 0.0
    b = 0.0
    for k in range(n):
        a += vy[k] * vy[k]
        d += vx[k] * vx[k]
        b += vy[k] * vx[k]
    mean = 0.5 * (a + d)
    half = math.sqrt((0.5 * (a - d)) ** 2 + b * b)
    l1 = mean + half
    s1 = math.sqrt(max(l1, 0.0))
    if s1 <= radius:
        return
    s2 = math.sqrt(max(mean - half, 0.0))
    f1 = radius / s1
    f2 = radius / s2 if s2 > radius else 1.0
    e1y, e1x = b, l1 - a
    alt_y, alt_x = l1 - d, b
    if alt_y * alt_y + alt_x * alt_x > e1y * e1y + e1x * e1x:
        e1y, e1x = alt_y, alt_x
    norm = math.sqrt(e1y * e1y + e1x * e1x)
    if norm < 1e-30:
        e1y, e1x = 1.0, 0.0
    else:
        e1y /= norm
        e1x /= norm
    pyy = f1 * e1y * e1y + f2 * e1x * e1x
    pxx = f1 * e1x * e1x + f2 * e1y * e1y
    pyx = (f1 - f2) * e1y * e1x
    for k in range(n):
        gy, gx = vy[k], vx[k]
        vy[k] = pyy * gy + pyx * gx
        vx[k] = pyx * gy + pxx * gx


@numba.njit(cache=True, fastmath=True)
def _project_tv(vy: np.ndarray, vx: np.ndarray, radius: float) -> None:
    """In place: every bin's 2-vector (vy[k], vx[k]) onto the l2 ball of ``radius``."""
    for k in range(vy.shape[0]):
        m = math.sqrt(vy[k] * vy[k] + vx[k] * vx[k])
        if m > radius:
            f = radius / m
            vy[k] *= f
            vx[k] *= f


@numba.njit(cache=True)
def _add_rows(part: np.ndarray, stats: np.ndarray) -> None:
    """stats[k] += sum over rows of part[:, k] (the per-row partial sums of a parallel pass)."""
    for r in range(part.shape[0]):
        for k in range(part.shape[1]):
            stats[k] += part[r, k]


@numba.njit(cache=True, parallel=True, fastmath=True)
def spmm(indptr, indices, data, x, out):  # noqa: ANN001, ANN201
    """out (rows, bins) = M @ x for CSR M and x (cols, bins)."""
    rows = out.shape[0]
    bins = out.shape[1]
    for r in numba.prange(rows):
        acc = np.zeros(bins, dtype=np.float32)
        for e in range(indptr[r], indptr[r + 1]):
            w = data[e]
            j = indices[e]
            for b in range(bins):
                acc[b] += w * x[j, b]
        for b in range(bins):
            out[r, b] = acc[b]


@numba.njit(cache=True, parallel=True, fastmath=True)
def dual_data(indptr, indices, data, ubar, p, q, au, sig, lam, stats):  # noqa: ANN001, ANN201
    """q <- prox(q + sig (A ubar - p)); au: A u of the previous primal iterate, updated to A u.

    stats[0] += ||(q - q+)/sig + A(ubar - u)||^2, stats[1] += ||q+/sig||^2, stats[2] += ||A u||^2,
    stats[3] += ||A u - p||^2.
    """
    rows = q.shape[0]
    bins = q.shape[1]
    part = np.zeros((rows, 4), dtype=np.float64)
    for r in numba.prange(rows):
        acc = np.zeros(bins, dtype=np.float32)
        for e in range(indptr[r], indptr[r + 1]):
            w = data[e]
            j = indices[e]
            for b in range(bins):
                acc[b] += w * ubar[j, b]
        s = sig[r]
        inv_s = 1.0 / s
        scale = 1.0 / (1.0 + s / lam)
        d0 = 0.0
        d1 = 0.0
        d2 = 0.0
        d3 = 0.0
        for b in range(bins):
            a_ub = acc[b]
            a_u = 0.5 * (a_ub + au[r, b])  # ubar = 2u - u_prev  =>  A u = (A ubar + A u_prev)/2
            q_old = q[r, b]
            q_new = (q_old + s * (a_ub - p[r, b])) * scale
            res = (q_old - q_new) * inv_s + (a_ub - a_u)
            d0 += res * res
            d1 += q_new * q_new * inv_s * inv_s
            d2 += a_u * a_u
            d3 += (a_u - p[r, b]) * (a_u - p[r, b])
            q[r, b] = q_new
            au[r, b] = a_u
        part[r, 0] = d0
        part[r, 1] = d1
        part[r, 2] = d2
        part[r, 3] = d3
    _add_rows(part, stats)


@numba.njit(cache=True, parallel=True, fastmath=True)
def dual_reg(ubar, u, y, sig, radius, method, stats):  # noqa: ANN001, ANN201
    """y (2, ny, nx, bins) <- proj(y + sig D ubar), D forward differences (zero last slot).

    stats as in ``dual_data`` for this block (D u = D ubar - D(ubar - u)); stats[3] += R(D u).
    """
    ny, nx, bins = u.shape
    inv_s = 1.0 / sig
    part = np.zeros((ny, 4), dtype=np.float64)
    for i in numba.prange(ny):
        vy = np.empty(bins, dtype=np.float32)
        vx = np.empty(bins, dtype=np.float32)
        gy_d = np.empty(bins, dtype=np.float32)
        gx_d = np.empty(bins, dtype=np.float32)
        d0 = 0.0
        d1 = 0.0
        d2 = 0.0
        d3 = 0.0
        for j in range(nx):
            my = 0.0
            mx = 0.0
            sy = 0.0
            sx = 0.0
            sxy = 0.0
            tv = 0.0
            for b in range(bins):
                ub = ubar[i, j, b]
                dd = ub - u[i, j, b]
                if i < ny - 1:
                    gy = ubar[i + 1, j, b] - ub
                    gy_d[b] = (ubar[i + 1, j, b] - u[i + 1, j, b]) - dd
                else:
                    gy = 0.0
                    gy_d[b] = 0.0
                if j < nx - 1:
                    gx = ubar[i, j + 1, b] - ub
                    gx_d[b] = (ubar[i, j + 1, b] - u[i, j + 1, b]) - dd
                else:
                    gx = 0.0
                    gx_d[b] = 0.0
                vy[b] = y[0, i, j, b] + sig * gy
                vx[b] = y[1, i, j, b] + sig * gx
                gu_y = gy - gy_d[b]
                gu_x = gx - gx_d[b]
                d2 += gu_y * gu_y + gu_x * gu_x
                if method == 0:
                    my = max(my, abs(gu_y))
                    mx = max(mx, abs(gu_x))
                elif method == 1:
                    sy += gu_y * gu_y
                    sx += gu_x * gu_x
                    sxy += gu_y * gu_x
                else:
                    tv += math.sqrt(gu_y * gu_y + gu_x * gu_x)
            if method == 0:
                d3 += my + mx
            elif method == 1:
                mean = 0.5 * (sy + sx)
                half = math.sqrt((0.5 * (sy - sx)) ** 2 + sxy * sxy)
                d3 += math.sqrt(max(mean + half, 0.0)) + math.sqrt(max(mean - half, 0.0))
            else:
                d3 += tv
            if method == 0:
                _project_l1(vy, radius)
                _project_l1(vx, radius)
            elif method == 1:
                _project_spectral(vy, vx, radius)
            else:
                _project_tv(vy, vx, radius)
            for b in range(bins):
                ry = (y[0, i, j, b] - vy[b]) * inv_s + gy_d[b]
                rx = (y[1, i, j, b] - vx[b]) * inv_s + gx_d[b]
                d0 += ry * ry + rx * rx
                d1 += (vy[b] * vy[b] + vx[b] * vx[b]) * inv_s * inv_s
                y[0, i, j, b] = vy[b]
                y[1, i, j, b] = vx[b]
        part[i, 0] = d0
        part[i, 1] = d1
        part[i, 2] = d2
        part[i, 3] = d3
    _add_rows(part, stats)


@numba.njit(cache=True, parallel=True, fastmath=True)
def dual_reg_step(ubar, y, sig, radius, method):  # noqa: ANN001, ANN201
    """``dual_reg`` without the residual and objective sums (the iterations between checks)."""
    ny, nx, bins = ubar.shape
    s32 = np.float32(sig)
    for i in numba.prange(ny):
        vy = np.empty(bins, dtype=np.float32)
        vx = np.empty(bins, dtype=np.float32)
        for j in range(nx):
            for b in range(bins):
                ub = ubar[i, j, b]
                gy = ubar[i + 1, j, b] - ub if i < ny - 1 else np.float32(0.0)
                gx = ubar[i, j + 1, b] - ub if j < nx - 1 else np.float32(0.0)
                vy[b] = y[0, i, j, b] + s32 * gy
                vx[b] = y[1, i, j, b] + s32 * gx
            if method == 0:
                _project_l1(vy, radius)
                _project_l1(vx, radius)
            elif method == 1:
                _project_spectral(vy, vx, radius)
            else:
                _project_tv(vy, vx, radius)
            for b in range(bins):
                y[0, i, j, b] = vy[b]
                y[1, i, j, b] = vx[b]


@numba.njit(cache=True, parallel=True, fastmath=True)
def primal(t_indptr, t_indices, t_data, q, y, u, ubar, tau, nonneg, stats):  # noqa: ANN001, ANN201
    """u+ = max(0, u - tau_j (A^T q + D^T y)), ubar = 2 u+ - u (tau (ny, nx) per pixel).

    stats[0] += ||(u - u+)/tau||^2, stats[1] += ||u+/tau||^2, stats[2] += ||K^T y||^2.
    """
    ny, nx, bins = u.shape
    part = np.zeros((ny, 3), dtype=np.float64)
    for i in numba.prange(ny):
        acc = np.empty(bins, dtype=np.float32)
        p0 = 0.0
        p1 = 0.0
        p2 = 0.0
        for j in range(nx):
            pix = i * nx + j
            for b in range(bins):
                acc[b] = np.float32(0.0)
            for e in range(t_indptr[pix], t_indptr[pix + 1]):
                w = t_data[e]
                r = t_indices[e]
                for b in range(bins):
                    acc[b] += w * q[r, b]
            t = np.float32(tau[i, j])
            inv_t = 1.0 / tau[i, j]
            c0 = np.float32(0.0)
            c1 = np.float32(0.0)
            c2 = np.float32(0.0)
            # D^T y = -(y_y[i] - y_y[i-1]) - (y_x[j] - y_x[j-1]), with the zero last slots
            wy0 = np.float32(1.0 if i < ny - 1 else 0.0)
            wy1 = np.float32(1.0 if i > 0 else 0.0)
            wx0 = np.float32(1.0 if j < nx - 1 else 0.0)
            wx1 = np.float32(1.0 if j > 0 else 0.0)
            two = np.float32(2.0)
            zero = np.float32(0.0)
            im = max(i - 1, 0)
            jm = max(j - 1, 0)
            for b in range(bins):
                div = (
                    wy1 * y[0, im, j, b]
                    - wy0 * y[0, i, j, b]
                    + wx1 * y[1, i, jm, b]
                    - wx0 * y[1, i, j, b]
                )
                g = acc[b] + div
                old = u[i, j, b]
                new = old - t * g
                if nonneg:
                    new = max(new, zero)
                ch = old - new
                c0 += ch * ch
                c1 += new * new
                c2 += g * g
                u[i, j, b] = new
                ubar[i, j, b] = two * new - old
            p0 += c0 * inv_t * inv_t
            p1 += c1 * inv_t * inv_t
            p2 += c2
        part[i, 0] = p0
        part[i, 1] = p1
        part[i, 2] = p2
    _add_rows(part, stats)


def threads(requested: int | None = None) -> int:
    """Set numba's thread count (``requested``, else torch's setting), bounded by its maximum."""
    import torch

    n = requested if requested is not None else torch.get_num_threads()
    n = max(1, min(int(n), int(numba.config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]
    numba.set_num_threads(n)
    return n


_OPERATORS: dict[int, tuple[object, FastOperator]] = {}


class FastOperator:
    """A 2D projector's CSR matrix (rays x pixels) and transpose, prepared for the kernels.

    Built once per geometry (``for_projector`` keeps it on the projector object, which the
    foundation caches per geometry), with the row and column sums the diagonal steps and SIRT use.
    """

    def __init__(self, matrix, transpose, image_shape: tuple[int, int]) -> None:  # noqa: ANN001
        a = matrix.tocsr()
        at = transpose.tocsr()
        self.shape = (int(image_shape[0]), int(image_shape[1]))
        self.rays = int(a.shape[0])
        self.a = (a.indptr.astype(np.int64), a.indices.astype(np.int32), a.data.astype(np.float32))
        self.at = (
            at.indptr.astype(np.int64),
            at.indices.astype(np.int32),
            at.data.astype(np.float32),
        )
        self.row_sums = np.asarray(abs(a).sum(axis=1), dtype=np.float64).ravel()
        self.col_sums = np.asarray(abs(a).sum(axis=0), dtype=np.float64).ravel()

    @classmethod
    def for_projector(cls, projector) -> FastOperator:  # noqa: ANN001
        """The prepared operator of a ``SparseProjector``, kept per system matrix (LRU of 4)."""
        a, at = projector._scipy
        key = id(a)
        entry = _OPERATORS.get(key)
        if entry is None or entry[0] is not a:
            entry = (a, cls(a, at, tuple(projector.domain_shape)))
            _OPERATORS[key] = entry
            while len(_OPERATORS) > 4:
                _OPERATORS.pop(next(iter(_OPERATORS)))
        return entry[1]

    def forward(self, x: np.ndarray) -> np.ndarray:
        out = np.empty((self.rays, x.shape[-1]), dtype=np.float32)
        spmm(*self.a, x.reshape(-1, x.shape[-1]), out)
        return out

    def adjoint(self, y: np.ndarray) -> np.ndarray:
        out = np.empty((self.shape[0] * self.shape[1], y.shape[-1]), dtype=np.float32)
        spmm(*self.at, y, out)
        return out.reshape(*self.shape, y.shape[-1])


def sirt(op: FastOperator, p: np.ndarray, iterations: int, nonneg: bool = True) -> np.ndarray:
    """SIRT in the (ny, nx, bins) layout: x += C A^T R (p - A x); p is (rays, bins)."""
    bins = p.shape[1]
    inv_row = np.where(op.row_sums > 1e-6, 1.0 / np.maximum(op.row_sums, 1e-6), 0.0)
    inv_col = np.where(op.col_sums > 1e-6, 1.0 / np.maximum(op.col_sums, 1e-6), 0.0)
    inv_row = inv_row.astype(np.float32)[:, None]
    inv_col = inv_col.astype(np.float32).reshape(*op.shape, 1)
    x = np.zeros((*op.shape, bins), dtype=np.float32)
    for _ in range(iterations):
        residual = (p - op.forward(x)) * inv_row
        x += inv_col * op.adjoint(residual)
        if nonneg:
            np.maximum(x, 0.0, out=x)
    return x


def pdhg_spectral(
    op: FastOperator,
    p: np.ndarray,
    *,
    method: str,
    lam: float,
    iterations: int,
    tol: float,
    nonneg: bool = True,
    steps: str = "diagonal",
    balance: float = 1.0,
    adaptive: bool = False,
    norm_a: float | None = None,
    x0: np.ndarray | None = None,
    duals: tuple[np.ndarray, np.ndarray] | None = None,
    check_every: int = 5,
    callback=None,  # noqa: ANN001
) -> tuple[np.ndarray, list[dict[str, float]], tuple[np.ndarray, np.ndarray]]:
    """PDHG for min_{u>=0} lam/2 ||Au - p||^2 + R(Du); p (rays, bins) -> u (ny, nx, bins).

    ``steps="scalar"``: paper D Algorithm 1 (tau = 1/(||A|| + ||D||), sigma_1 = 1/||A||,
    sigma_2 = 1/||D||; needs ``norm_a``). ``steps="diagonal"``: Pock & Chambolle (2011)
    diagonal preconditioning with alpha = 1: sigma_i = 1/sum_j |K_ij| per ray and per gradient
    row (= 1/2), tau_j = 1/sum_i |K_ij| per pixel (= 1/(column sum of A + 4)); no norm needed.
    ``callback(iteration, record) -> bool`` may stop the loop. Stops when both relative
    residuals fall below ``tol`` (tol <= 0: never); they and the objective are summed on the
    first two iterations, every ``check_every``-th and the last (the regulariser block's sums cost
    about a third of its pass), and records in between repeat the last values.
    """
    bins = p.shape[1]
    ny, nx = op.shape
    code = METHOD_CODES[method]
    if steps == "scalar":
        if norm_a is None:
            raise ValueError("scalar steps need ||A||")
        norm_d = math.sqrt(8.0)
        tau = np.full(op.shape, 1.0 / (norm_a + norm_d), dtype=np.float64)
        sig_a = np.full(op.rays, 1.0 / norm_a, dtype=np.float64)
        sig_d = 1.0 / norm_d
    elif steps == "diagonal":
        tau = (1.0 / (op.col_sums + 4.0)).reshape(op.shape)
        sig_a = 1.0 / np.maximum(op.row_sums, 1e-12)
        sig_d = 0.5
    else:
        raise ValueError(f"steps must be 'scalar' or 'diagonal', got {steps!r}")
    if not balance > 0:
        raise ValueError(f"balance must be positive, got {balance!r}")
    tau = tau * balance
    sig_a = sig_a / balance
    sig_d = sig_d / balance
    u = (
        np.zeros((ny, nx, bins), dtype=np.float32)
        if x0 is None
        else np.ascontiguousarray(x0, dtype=np.float32).copy()
    )
    if nonneg:
        np.maximum(u, 0.0, out=u)
    ubar = u.copy()
    au = op.forward(u)  # A u of the entering iterate (u_prev = u at the start)
    if duals is None:
        q = np.zeros((op.rays, bins), dtype=np.float32)
        y = np.zeros((2, ny, nx, bins), dtype=np.float32)
    else:
        q = np.ascontiguousarray(duals[0], dtype=np.float32).copy()
        y = np.ascontiguousarray(duals[1], dtype=np.float32).copy()
        if q.shape != (op.rays, bins) or y.shape != (2, ny, nx, bins):
            raise ValueError("warm-start duals do not match the problem's shapes")
    p32 = np.ascontiguousarray(p, dtype=np.float32)
    records: list[dict[str, float]] = []
    stats = np.zeros(11, dtype=np.float64)
    a_ptr, a_idx, a_val = op.a
    t_ptr, t_idx, t_val = op.at
    alpha = 0.5
    last: dict[str, float] = {}
    p_res = d_res = math.inf
    for it in range(1, iterations + 1):
        stats[:] = 0.0
        dual_data(
            a_ptr, a_idx, a_val, ubar.reshape(-1, bins), p32, q, au, sig_a, float(lam), stats[0:4]
        )
        measure = it <= 2 or it % check_every == 0 or it == iterations or adaptive
        if measure:
            dual_reg(ubar, u, y, float(sig_d), 1.0, code, stats[4:8])
        else:
            dual_reg_step(ubar, y, float(sig_d), 1.0, code)
        primal(t_ptr, t_idx, t_val, q, y, u, ubar, tau, nonneg, stats[8:11])
        if measure:
            d_res = math.sqrt(stats[0] + stats[4]) / max(
                math.sqrt(stats[1] + stats[5]) + math.sqrt(stats[2] + stats[6]), 1e-30
            )
            p_res = math.sqrt(stats[8]) / max(math.sqrt(stats[9]) + math.sqrt(stats[10]), 1e-30)
            last = {
                "objective": 0.5 * lam * stats[3] + stats[7],
                "residual": max(p_res, d_res),
                "primal_residual": p_res,
                "dual_residual": d_res,
            }
        # between checks the record repeats the last measured values (marked measured: 0)
        record = {"iteration": it, **last, "measured": 1.0 if measure else 0.0}
        records.append(record)
        if adaptive:  # Goldstein, Li & Yuan (2015): balance the residuals at fixed tau * sigma
            p_abs, d_abs = math.sqrt(stats[8]), math.sqrt(stats[0] + stats[4])
            factor = 1.0
            if p_abs > 1.5 * d_abs:
                factor = 1.0 / (1.0 - alpha)
            elif d_abs > 1.5 * p_abs:
                factor = 1.0 - alpha
            if factor != 1.0:
                alpha *= 0.95
                tau = tau * factor
                sig_a = sig_a / factor
                sig_d = sig_d / factor
        if callback is not None and callback(it, record, u):
            break
        if measure and tol > 0 and p_res < tol and d_res < tol:
            break
    return u, records, (q, y)
