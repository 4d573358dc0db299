"""3D parallel-beam projector: one 2D Joseph matrix applied to every slice (sparse x dense matmul)."""

from __future__ import annotations

import numpy as np
import torch

from algorithms.geometry import Parallel3D
from algorithms.operators._projector2d import system_matrix_2d
from algorithms.operators._sparse import csr_apply, to_torch_csr
from algorithms.operators._subpixels import row_offsets
from algorithms.operators.base import LinearOperator, resolve_device


def row_interpolation(geometry: Parallel3D) -> np.ndarray | None:
    """(rows, nz) weights taking volume slices to detector rows, or None when rows == slices.

    Rays are horizontal, so detector row r sees the volume at height v_r: linear interpolation
    between the two nearest slice centres, the edge slice's value up to the volume's face, zero
    beyond it. A row taller than a slice
    averages several heights across its pitch (``_subpixels``), so that no slice is skipped.
    """
    nz = geometry.volume.shape[0]
    vz = geometry.volume.voxel_size[0]
    if geometry.one_slice_per_row:
        return None
    offsets = row_offsets(geometry)
    weights = np.zeros((geometry.det_rows, nz))
    for offset in offsets:
        v = geometry.det_row_centers() + offset * geometry.det_spacing[0]
        pos = v / vz + (nz - 1) / 2.0  # fractional slice index of each detector row
        # an edge slice fills its voxel up to the volume's face, half a slice beyond its centre:
        # heights there read it whole (linear interpolation towards a zero slice made a long
        # object's edge slices come out 20 % bright under SIRT), and only beyond the face is zero
        inside = (pos >= -0.5) & (pos <= nz - 0.5)
        pos = np.where(inside, np.clip(pos, 0.0, nz - 1.0), -2.0)
        k0 = np.floor(pos).astype(np.int64)
        w1 = pos - k0
        for k, w in ((k0, 1.0 - w1), (k0 + 1, w1)):
            ok = (k >= 0) & (k < nz)
            np.add.at(weights, (np.nonzero(ok)[0], k[ok]), w[ok] / len(offsets))
    return weights


class Parallel3DProjector(LinearOperator):
    """(nz, ny, nx) -> (angles, rows, cols) for a ``Parallel3D`` geometry, and its exact adjoint.

    In-plane discretisation is the 2D Joseph matrix of ``geometry.slice_geometry()``; every slice
    is projected with it in one sparse x dense product (batch axes and slices together).
    """

    def __init__(self, geometry: Parallel3D, device: str | torch.device = "cpu") -> None:
        if not isinstance(geometry, Parallel3D):
            raise TypeError(
                f"Parallel3DProjector needs a Parallel3D geometry, got {type(geometry)}"
            )
        self.geometry = geometry
        self.device = resolve_device(device)
        self.domain_shape = geometry.volume.shape
        self.range_shape = geometry.data_shape
        self._slice_matrices = system_matrix_2d(geometry.slice_geometry())
        rows = row_interpolation(geometry)
        self._rows = None if rows is None else torch.from_numpy(rows).float().to(self.device)
        self._torch: tuple[torch.Tensor, torch.Tensor] | None = None

    def _tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._torch is None:
            a, at = self._slice_matrices
            self._torch = (to_torch_csr(a, self.device), to_torch_csr(at, self.device))
        return self._torch

    def _split(self, x: torch.Tensor, shape: tuple[int, ...]) -> tuple[torch.Tensor, tuple]:
        if tuple(x.shape[x.ndim - 3 :]) != shape:
            raise ValueError(f"expected (..., {', '.join(map(str, shape))}), got {tuple(x.shape)}")
        batch = tuple(x.shape[: x.ndim - 3])
        x = x.to(device=self.device, dtype=torch.float32).reshape(-1, *shape)
        return x, batch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        vol, batch = self._split(x, self.domain_shape)
        b, nz, ny, nx = vol.shape
        n_a, _, n_d = self.range_shape
        cols = vol.reshape(b * nz, ny * nx).T  # (pixels, b * nz)
        sino = csr_apply(self._tensors()[0], cols).reshape(n_a, n_d, b, nz)
        if self._rows is None:
            out = sino.permute(2, 0, 3, 1)  # (b, angles, rows, det)
        else:
            out = torch.einsum("adbk,rk->bard", sino, self._rows)
        return out.reshape(*batch, *self.range_shape)

    def adjoint(self, y: torch.Tensor) -> torch.Tensor:
        proj, batch = self._split(y, self.range_shape)
        b = proj.shape[0]
        n_a, _, n_d = self.range_shape
        nz, ny, nx = self.domain_shape
        if self._rows is None:
            sino = proj.permute(1, 3, 0, 2)  # (angles, det, b, nz)
        else:
            sino = torch.einsum("bard,rk->adbk", proj, self._rows)
        cols = csr_apply(self._tensors()[1], sino.reshape(n_a * n_d, b * nz))
        return cols.T.reshape(*batch, nz, ny, nx)
