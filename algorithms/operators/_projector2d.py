"""Shared machinery of the 2D sparse projectors: system matrices per geometry and angle subsets."""

from __future__ import annotations

from typing import Self

import numpy as np
import scipy.sparse as sp
import torch

from algorithms.geometry import Fan2D, Parallel2D
from algorithms.operators._joseph import joseph_matrix_2d
from algorithms.operators._sparse import SparseProjector, cached_matrices
from algorithms.operators._subpixels import column_offsets
from algorithms.rays import ray_bundle


def system_matrix_2d(geometry: Parallel2D | Fan2D) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(A, A^T) of a 2D geometry, float32 CSR of shape (angles * detector, ny * nx); cached.

    A detector pixel wider than a voxel (at the rotation axis) is the mean of several Joseph rays
    across its width (``_subpixels``), so that every voxel is reached.
    """

    def build() -> sp.csr_matrix:
        offsets = column_offsets(geometry)
        total: sp.csr_matrix | None = None
        for offset in offsets:
            origins, directions = ray_bundle(geometry, subpixel=(offset, 0.0))
            part = joseph_matrix_2d(origins, directions, geometry.volume)
            total = part if total is None else total + part
        assert total is not None
        if len(offsets) > 1:
            total = (total * np.float32(1.0 / len(offsets))).astype(np.float32).tocsr()
            total.sort_indices()
        return total

    return cached_matrices(geometry, build)


class Projector2D(SparseProjector):
    """(ny, nx) -> (angles, detector) for a 2D geometry, with its exact adjoint."""

    geometry_type: type = Parallel2D

    def __init__(
        self,
        geometry: Parallel2D | Fan2D,
        device: str | torch.device = "cpu",
        *,
        matrices: tuple[sp.csr_matrix, sp.csr_matrix] | None = None,
    ) -> None:
        if not isinstance(geometry, self.geometry_type):
            raise TypeError(
                f"{type(self).__name__} needs a {self.geometry_type.__name__} geometry, "
                f"got {type(geometry).__name__}"
            )
        self.geometry = geometry
        a, at = matrices if matrices is not None else system_matrix_2d(geometry)
        super().__init__(a, at, geometry.volume.shape, geometry.data_shape, device)

    def angle_subset(self, indices: np.ndarray | list[int]) -> Self:
        """The projector of the angles ``indices`` only: rows of this matrix, no rebuild (SART)."""
        idx = np.asarray(indices, dtype=np.int64).ravel()
        sub = self.geometry.with_angles(tuple(self.geometry.angles_array()[idx]))
        det = self.range_shape[-1]
        rows = (idx[:, None] * det + np.arange(det)[None, :]).ravel()
        # not through the LRU cache: a SART sweep makes one subset per angle, which would evict
        # the full matrices every projector of this geometry shares
        block = self.matrix[rows]
        return type(self)(sub, self.device, matrices=(block, block.T.tocsr()))
