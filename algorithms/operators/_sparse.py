"""Projectors stored as a sparse system matrix (torch CSR) with its explicit transpose."""

from __future__ import annotations

import threading
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from algorithms.operators.base import LinearOperator, resolve_device

_CACHE_SIZE = 6  # system matrices kept per process (a 256^2 x 180 x 256 pair is ~320 MB)
_cache: OrderedDict[Any, tuple[sp.csr_matrix, sp.csr_matrix]] = OrderedDict()
_cache_lock = threading.Lock()


def cached_matrices(
    key: Any, build: Callable[[], sp.csr_matrix]
) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(A, A^T) as CSR for ``key`` (a frozen geometry), built once and kept in a small LRU cache."""
    with _cache_lock:
        if key in _cache:
            _cache.move_to_end(key)
            return _cache[key]
    matrix = build()
    pair = (matrix, matrix.T.tocsr())
    with _cache_lock:
        _cache[key] = pair
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return pair


def clear_matrix_cache() -> None:
    """Drop every cached system matrix (frees memory; the next projector rebuilds)."""
    with _cache_lock:
        _cache.clear()


def to_torch_csr(matrix: sp.csr_matrix, device: torch.device) -> torch.Tensor:
    """scipy CSR -> torch CSR (int32 indices, which torch's CPU kernels run ~4x faster than int64)."""
    m = matrix if matrix.has_sorted_indices else matrix.sorted_indices()
    index_dtype = np.int32 if m.nnz < 2**31 - 1 else np.int64
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR is beta"
        tensor = torch.sparse_csr_tensor(
            torch.from_numpy(m.indptr.astype(index_dtype, copy=False)),
            torch.from_numpy(m.indices.astype(index_dtype, copy=False)),
            torch.from_numpy(m.data.astype(np.float32, copy=False)),
            size=m.shape,
            check_invariants=False,
        )
    return tensor.to(device)


SMALL_WORK = 1 << 21  # multiply-adds below which one CPU thread beats a parallel region


@contextmanager
def single_thread_if_small(work: int, device: torch.device) -> Iterator[None]:
    """Run small CPU kernels on one thread: a parallel region costs more than it saves there,
    and on an oversubscribed machine each one can wait a scheduler time slice (measured: 20 ms
    per call for a 10k-entry mat-vec with 2 threads under load, 0.02 ms with one)."""
    threads = torch.get_num_threads()
    if device.type != "cpu" or work >= SMALL_WORK or threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def csr_apply(matrix: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``matrix @ x`` for x of shape (n,) or (n, k), float32."""
    columns = 1 if x.ndim == 1 else x.shape[1]
    with single_thread_if_small(matrix._nnz() * columns, matrix.device):
        if x.ndim == 1:
            return torch.mv(matrix, x)
        return torch.mm(matrix, x.contiguous())


class SparseProjector(LinearOperator):
    """A projector given by a sparse matrix over flattened volume and data arrays.

    ``forward`` maps (*batch, *domain_shape) to (*batch, *range_shape) as ``A @ x`` per batch
    item (all items in one sparse x dense product); ``adjoint`` multiplies by the stored
    transpose, so it is exact to float32 rounding.
    """

    def __init__(
        self,
        matrix: sp.csr_matrix,
        transpose: sp.csr_matrix,
        domain_shape: tuple[int, ...],
        range_shape: tuple[int, ...],
        device: str | torch.device = "cpu",
    ) -> None:
        self.domain_shape = tuple(domain_shape)
        self.range_shape = tuple(range_shape)
        self.device = resolve_device(device)
        if matrix.shape != (int(np.prod(range_shape)), int(np.prod(domain_shape))):
            raise ValueError(f"matrix shape {matrix.shape} does not match the operator shapes")
        self._scipy = (matrix, transpose)
        self._torch: tuple[torch.Tensor, torch.Tensor] | None = None

    @property
    def matrix(self) -> sp.csr_matrix:
        """The system matrix (rays, voxels) as scipy CSR float32."""
        return self._scipy[0]

    def _tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._torch is None:
            a, at = self._scipy
            self._torch = (to_torch_csr(a, self.device), to_torch_csr(at, self.device))
        return self._torch

    def _apply(
        self, m: torch.Tensor, x: torch.Tensor, in_shape: Sequence[int], out_shape: Sequence[int]
    ) -> torch.Tensor:
        nd = len(in_shape)
        if tuple(x.shape[x.ndim - nd :]) != tuple(in_shape):
            raise ValueError(
                f"expected (..., {', '.join(map(str, in_shape))}), got {tuple(x.shape)}"
            )
        batch = tuple(x.shape[: x.ndim - nd])
        x = x.to(device=self.device, dtype=torch.float32)
        if not batch:
            return csr_apply(m, x.reshape(-1)).reshape(tuple(out_shape))
        flat = x.reshape(-1, int(np.prod(in_shape)))
        return csr_apply(m, flat.T).T.reshape(*batch, *out_shape)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._apply(self._tensors()[0], x, self.domain_shape, self.range_shape)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        return self._apply(self._tensors()[1], y, self.range_shape, self.domain_shape)
