"""SART and OS-SART (ordered subsets of projection angles) with random or golden-angle ordering."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
import torch

from algorithms.operators.base import LinearOperator
from algorithms.progress import Callback
from algorithms.recon.result import IterationReporter, ReconResult, norm
from algorithms.recon.sirt import safe_inverse

SubsetOrder = Literal["random", "golden", "sequential"]
GOLDEN_FRACTION = (np.sqrt(5.0) - 1.0) / 2.0  # 0.618...: successive subsets ~111 degrees apart


class _AngleRows(LinearOperator):
    """The rows of ``op`` for some angles (axis 0 of its range): generic but costs a full A x."""

    def __init__(self, op: LinearOperator, indices: np.ndarray) -> None:
        self.op = op
        self.indices = torch.as_tensor(indices, dtype=torch.long, device=op.device)
        self.domain_shape = op.domain_shape
        self.range_shape = (len(indices), *op.range_shape[1:])
        self.device = op.device

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.op.forward(x).index_select(0, self.indices)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        full = torch.zeros(self.op.range_shape, dtype=y.dtype, device=y.device)
        full.index_copy_(0, self.indices, y)
        return self.op.adjoint(full)


Prepared = dict[int, tuple[LinearOperator, torch.Tensor, torch.Tensor]]
_PREPARED_CACHE: OrderedDict[Any, Prepared] = OrderedDict()
_PREPARED_CACHE_SIZE = 2  # subset operators together hold one more copy of the system matrix


def _prepared_subsets(
    op: LinearOperator,
    groups: list[np.ndarray],
    subset_operator: Callable[[np.ndarray], LinearOperator] | None,
) -> Prepared:
    """Per subset (keyed by its first angle index): A_s, R_s = 1/(A_s 1), C_s = 1/(A_s^T 1).

    Cached per (geometry, device, partition) when the operator carries a ``geometry`` (the
    projectors do) and no custom ``subset_operator`` is given, so repeated sweeps skip the set-up.
    """
    geometry = getattr(op, "geometry", None)
    key = None
    if subset_operator is None and geometry is not None:
        partition = tuple(sorted(tuple(int(i) for i in g) for g in groups))
        key = (type(op).__name__, geometry, str(op.device), partition)
        if key in _PREPARED_CACHE:
            _PREPARED_CACHE.move_to_end(key)
            return _PREPARED_CACHE[key]
    factory = subset_operator or getattr(op, "angle_subset", None)
    ones_x = torch.ones(op.domain_shape, dtype=torch.float32, device=op.device)
    r_inv_all = safe_inverse(op.forward(ones_x))  # a subset's row sums are rows of the full ones
    prepared: Prepared = {}
    for idx in groups:
        sub = factory(idx) if factory is not None else _AngleRows(op, idx)
        index = torch.as_tensor(idx, dtype=torch.long, device=op.device)
        ones_y = torch.ones(sub.range_shape, dtype=torch.float32, device=op.device)
        prepared[int(idx[0])] = (
            sub,
            r_inv_all.index_select(0, index),
            safe_inverse(sub.adjoint(ones_y)),
        )
    if key is not None:
        _PREPARED_CACHE[key] = prepared
        while len(_PREPARED_CACHE) > _PREPARED_CACHE_SIZE:
            _PREPARED_CACHE.popitem(last=False)
    return prepared


def clear_subset_cache() -> None:
    """Drop the cached SART subset operators (frees their matrices)."""
    _PREPARED_CACHE.clear()


def subset_order(
    num_angles: int,
    subsets: int,
    order: SubsetOrder = "random",
    seed: int = 0,
    angles: Sequence[float] | None = None,
) -> list[np.ndarray]:
    """Partition angle indices into ``subsets`` interleaved groups and order the groups.

    Groups interleave in angle order (group j holds every ``subsets``-th angle), so each spans the
    whole range. ``golden``: group k of the sweep is the one nearest to k * 0.618 of the range,
    skipping used ones (so consecutive updates are far apart); ``random``: a seeded permutation;
    ``sequential``: in angle order (the slow baseline).
    """
    if not 1 <= subsets <= num_angles:
        raise ValueError(f"subsets must lie in [1, {num_angles}], got {subsets}")
    by_angle = np.argsort(np.asarray(angles)) if angles is not None else np.arange(num_angles)
    groups = [by_angle[j::subsets] for j in range(subsets)]
    if order == "sequential":
        sequence = list(range(subsets))
    elif order == "random":
        sequence = list(np.random.default_rng(seed).permutation(subsets))
    elif order == "golden":
        sequence, used = [], np.zeros(subsets, dtype=bool)
        for k in range(subsets):
            target = (k * GOLDEN_FRACTION) % 1.0 * subsets
            free = np.flatnonzero(~used)
            pick = int(free[np.argmin(np.abs(free - target))])
            used[pick] = True
            sequence.append(pick)
    else:
        raise ValueError(f"order must be 'random', 'golden' or 'sequential', got {order!r}")
    return [groups[j] for j in sequence]


def sart(
    op: LinearOperator,
    y: torch.Tensor,
    iterations: int = 1,
    subsets: int | None = None,
    relaxation: float = 1.0,
    order: SubsetOrder = "random",
    seed: int = 0,
    x0: torch.Tensor | None = None,
    nonneg: bool = True,
    angles: Sequence[float] | None = None,
    subset_operator: Callable[[np.ndarray], LinearOperator] | None = None,
    callback: Callback | None = None,
) -> ReconResult:
    """SART (one angle per subset, Andersen & Kak 1984) or OS-SART (``subsets`` < angles).

    For each subset s in the chosen order: x <- x + relaxation * C_s A_s^T R_s (y_s - A_s x), with
    R_s, C_s the inverse row / column sums of A_s; then max(x, 0) when ``nonneg``. ``iterations``
    counts sweeps over all subsets (the callback is called once per sweep). The range's axis 0 must
    be the angle axis. Subset operators come from ``subset_operator(indices)``, else from the
    projector's ``angle_subset(indices)`` (the Joseph projectors have it), else a generic row
    selection that costs a full projection per subset. ``angles`` (radians) only set the
    interleaving; by default the angle index order is taken as the angular order.

    Records per sweep: ``residual`` = sqrt(sum_s ||y_s - A_s x||^2) accumulated during the sweep (each
    subset's residual just before its update: free, lagging), except the last sweep's, which is
    ||y - A x|| of the final image; ``objective`` = residual^2/2.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if not 0.0 < relaxation < 2.0:
        raise ValueError(f"relaxation must lie in (0, 2), got {relaxation}")
    num_angles = int(op.range_shape[0])
    if angles is None and hasattr(op, "geometry"):
        angles = tuple(op.geometry.angles)
    groups = subset_order(num_angles, subsets or num_angles, order, seed, angles)
    data = y.to(device=op.device, dtype=torch.float32)
    by_first = _prepared_subsets(op, groups, subset_operator)
    data_by_first = {
        first: data.index_select(0, torch.as_tensor(idx, dtype=torch.long, device=op.device))
        for first, idx in ((int(g[0]), g) for g in groups)
    }
    x = (
        torch.zeros(op.domain_shape, dtype=torch.float32, device=op.device)
        if x0 is None
        else x0.to(device=op.device, dtype=torch.float32).clone()
    )
    reporter = IterationReporter(callback, iterations, stage="sart")
    data_norm = max(norm(data), 1e-30)
    stopped = False
    for sweep in range(1, iterations + 1):
        if sweep > 1 and order == "random":  # a fresh permutation each sweep
            groups = subset_order(
                num_angles, subsets or num_angles, order, seed + sweep - 1, angles
            )
        res_sq = 0.0
        for idx in groups:
            sub, r_inv, c_inv = by_first[int(idx[0])]
            y_s = data_by_first[int(idx[0])]
            residual = y_s - sub.forward(x)
            res_sq += float(torch.sum(residual * residual))
            x = x + relaxation * c_inv * sub.adjoint(r_inv * residual)
            if nonneg:
                x = torch.clamp(x, min=0.0)
        if sweep == iterations:
            # the last record is the final image's own residual (one extra projection in all),
            # so convergence.json ends where the summary's final_relative_residual does
            res_sq = float(torch.sum((data - op.forward(x)) ** 2))
        current = x
        if reporter.report(
            sweep,
            {
                "residual": res_sq**0.5,
                "relative_residual": res_sq**0.5 / data_norm,
                "objective": 0.5 * res_sq,
            },
            estimate=lambda current=current: current,  # type: ignore[misc]
        ):
            stopped = True
            break
    return ReconResult(image=x, convergence=reporter.records, stopped_early=stopped)
