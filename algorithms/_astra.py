"""The one bridge to the ASTRA Toolbox (GPLv3, optional): our geometries in ASTRA's terms, for tests
and benchmarks. ``astra`` is imported lazily; every 3D call first checks ``astra.use_cuda()``
because ASTRA's 3D code without a GPU kills the interpreter instead of raising.

Geometry mapping (both use the same frame, see ``algorithms.geometry``): ASTRA's 2D volume spans
x in [-nx vx / 2, nx vx / 2], y in [-ny vy / 2, ny vy / 2] with row 0 at +y; vector geometries
carry ray / source, detector centre d and pixel step u per angle. A ``center_offset`` c (pixels)
moves the detector centre to d - c * spacing * e_u, so that the rotation axis projects onto
column (n - 1)/2 + c.
"""

from __future__ import annotations

import types
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from algorithms.geometry import Cone3D, Fan2D, Geometry, Parallel2D, Parallel3D, VolumeGrid

# 2D CPU projector kinds per geometry type (ASTRA names)
PROJECTORS_2D = {"parallel2d": ("linear", "line", "strip"), "fan2d": ("line_fanflat",)}


def load_astra() -> types.ModuleType:
    """The astra module; ImportError with a hint when astra-toolbox is not installed."""
    try:
        import astra  # noqa: TID251 - this module is the one allowed home of astra
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("astra-toolbox is not installed (pip install astra-toolbox)") from exc
    return astra


def astra_available() -> bool:
    """True when astra-toolbox can be imported."""
    try:
        load_astra()
    except ImportError:
        return False
    return True


def cuda_available() -> bool:
    """True only when ASTRA really has a usable GPU (``has_feature('cuda')`` is unreliable)."""
    if not astra_available():
        return False
    return bool(load_astra().use_cuda())


def _require_cuda(what: str) -> None:
    if not cuda_available():
        raise RuntimeError(f"ASTRA {what} needs a CUDA GPU (3D ASTRA has no CPU code)")


def volume_geometry(grid: VolumeGrid) -> dict[str, Any]:
    """ASTRA volume geometry of a 2D or 3D grid (same extents and pixel sizes)."""
    astra = load_astra()
    if grid.ndim == 2:
        ny, nx = grid.shape
        vy, vx = grid.voxel_size
        return astra.create_vol_geom(ny, nx, -nx * vx / 2, nx * vx / 2, -ny * vy / 2, ny * vy / 2)
    nz, ny, nx = grid.shape
    vz, vy, vx = grid.voxel_size
    return astra.create_vol_geom(
        ny, nx, nz, -nx * vx / 2, nx * vx / 2, -ny * vy / 2, ny * vy / 2, -nz * vz / 2, nz * vz / 2
    )


def _frames(geometry: Geometry) -> tuple[np.ndarray, np.ndarray]:
    t = geometry.angles_array()
    ray = np.stack([np.sin(t), -np.cos(t)], axis=-1)
    e_u = np.stack([np.cos(t), np.sin(t)], axis=-1)
    return ray, e_u


def projection_geometry(geometry: Geometry) -> dict[str, Any]:
    """ASTRA projection geometry: ``parallel`` / ``fanflat`` when centred, ``*_vec`` otherwise;
    ``parallel3d_vec`` / ``cone_vec`` in 3D."""
    astra = load_astra()
    ray, e_u = _frames(geometry)
    angles = geometry.angles_array()
    if isinstance(geometry, Parallel2D):
        if geometry.center_offset == 0:
            return astra.create_proj_geom(
                "parallel", geometry.det_spacing, geometry.det_count, angles
            )
        d = -geometry.axis_u() * e_u
        vectors = np.concatenate([ray, d, geometry.det_spacing * e_u], axis=1)
        return astra.create_proj_geom("parallel_vec", geometry.det_count, vectors)
    if isinstance(geometry, Fan2D):
        if geometry.center_offset == 0:
            return astra.create_proj_geom(
                "fanflat",
                geometry.det_spacing,
                geometry.det_count,
                angles,
                geometry.source_origin,
                geometry.origin_detector,
            )
        src = geometry.source_origin * ray
        d = -geometry.origin_detector * ray - geometry.axis_u() * e_u
        vectors = np.concatenate([src, d, geometry.det_spacing * e_u], axis=1)
        return astra.create_proj_geom("fanflat_vec", geometry.det_count, vectors)
    zeros = np.zeros((len(angles), 1))
    ray3 = np.concatenate([ray, zeros], axis=1)
    e_u3 = np.concatenate([e_u, zeros], axis=1) * geometry.det_spacing[1]
    e_v3 = np.tile([0.0, 0.0, geometry.det_spacing[0]], (len(angles), 1))
    if isinstance(geometry, Parallel3D):
        d = -geometry.axis_u() * np.concatenate([e_u, zeros], axis=1)
        vectors = np.concatenate([ray3, d, e_u3, e_v3], axis=1)
        return astra.create_proj_geom(
            "parallel3d_vec", geometry.det_rows, geometry.det_cols, vectors
        )
    assert isinstance(geometry, Cone3D)
    src = geometry.source_origin * ray3
    d = -geometry.origin_detector * ray3 - geometry.axis_u() * np.concatenate([e_u, zeros], axis=1)
    vectors = np.concatenate([src, d, e_u3, e_v3], axis=1)
    return astra.create_proj_geom("cone_vec", geometry.det_rows, geometry.det_cols, vectors)


@contextmanager
def _projector_2d(geometry: Parallel2D | Fan2D, kind: str | None) -> Iterator[int]:
    astra = load_astra()
    kind = kind or PROJECTORS_2D[geometry.type][0]
    pid = astra.create_projector(
        kind, projection_geometry(geometry), volume_geometry(geometry.volume)
    )
    try:
        yield pid
    finally:
        astra.projector.delete(pid)


def forward_project(
    geometry: Geometry, volume: np.ndarray, projector: str | None = None
) -> np.ndarray:
    """ASTRA forward projection; 2D (angles, det) on the CPU, 3D (angles, rows, cols) on a GPU."""
    astra = load_astra()
    vol = np.ascontiguousarray(volume, dtype=np.float32)
    if isinstance(geometry, Parallel2D | Fan2D):
        with _projector_2d(geometry, projector) as pid:
            sid, sino = astra.create_sino(vol, pid)
            astra.data2d.delete(sid)
        return np.asarray(sino, dtype=np.float32)
    _require_cuda("3D forward projection")
    sid, proj = astra.create_sino3d_gpu(
        vol, projection_geometry(geometry), volume_geometry(geometry.volume)
    )
    astra.data3d.delete(sid)
    return np.ascontiguousarray(np.swapaxes(proj, 0, 1), dtype=np.float32)  # (rows,A,cols)->DX


def back_project(geometry: Geometry, data: np.ndarray, projector: str | None = None) -> np.ndarray:
    """ASTRA backprojection (the transpose of its forward projection)."""
    astra = load_astra()
    arr = np.ascontiguousarray(data, dtype=np.float32)
    if isinstance(geometry, Parallel2D | Fan2D):
        with _projector_2d(geometry, projector) as pid:
            bid, vol = astra.create_backprojection(arr, pid)
            astra.data2d.delete(bid)
        return np.asarray(vol, dtype=np.float32)
    _require_cuda("3D backprojection")
    bid, vol = astra.create_backprojection3d_gpu(
        np.ascontiguousarray(np.swapaxes(arr, 0, 1)),
        projection_geometry(geometry),
        volume_geometry(geometry.volume),
    )
    astra.data3d.delete(bid)
    return np.asarray(vol, dtype=np.float32)


def reconstruct_2d(
    geometry: Parallel2D | Fan2D,
    sinogram: np.ndarray,
    algorithm: str = "FBP",
    iterations: int = 1,
    projector: str | None = None,
    options: dict[str, Any] | None = None,
) -> np.ndarray:
    """Run an ASTRA CPU algorithm (``FBP``, ``SIRT``, ``SART``, ``CGLS``, ``BP``) on a 2D sinogram.

    ``options`` go to the algorithm's ``option`` dict (e.g. ``{"FilterType": "hann"}`` for FBP,
    ``{"MinConstraint": 0}`` for SIRT). ASTRA has no CPU fan-beam FBP.
    """
    astra = load_astra()
    with _projector_2d(geometry, projector) as pid:
        sid = astra.data2d.create(
            "-sino", projection_geometry(geometry), np.ascontiguousarray(sinogram, np.float32)
        )
        rid = astra.data2d.create("-vol", volume_geometry(geometry.volume), 0.0)
        cfg = astra.astra_dict(algorithm)
        cfg["ProjectorId"] = pid
        cfg["ProjectionDataId"] = sid
        cfg["ReconstructionDataId"] = rid
        cfg["option"] = dict(options or {})
        aid = astra.algorithm.create(cfg)
        try:
            astra.algorithm.run(aid, iterations)
            out = np.asarray(astra.data2d.get(rid), dtype=np.float32)
        finally:
            astra.algorithm.delete(aid)
            astra.data2d.delete([sid, rid])
    return out


class Session2D:
    """ASTRA 2D CPU forward/back projection with its data objects allocated once (for timing).

    ``fp(image)`` and ``bp(sinogram)`` store the input, run ASTRA's ``FP`` / ``BP`` algorithm and
    return a copy of the result; call ``close()`` (or use ``with``) to free the ASTRA objects.
    """

    def __init__(self, geometry: Parallel2D | Fan2D, projector: str | None = None) -> None:
        self._astra = astra = load_astra()
        kind = projector or PROJECTORS_2D[geometry.type][0]
        self._pid = astra.create_projector(
            kind, projection_geometry(geometry), volume_geometry(geometry.volume)
        )
        self._vid = astra.data2d.create("-vol", volume_geometry(geometry.volume), 0.0)
        self._sid = astra.data2d.create("-sino", projection_geometry(geometry), 0.0)
        self._algorithms = {}
        for name, key in (("FP", "VolumeDataId"), ("BP", "ReconstructionDataId")):
            cfg = astra.astra_dict(name)
            cfg["ProjectorId"] = self._pid
            cfg["ProjectionDataId"] = self._sid
            cfg[key] = self._vid
            self._algorithms[name] = astra.algorithm.create(cfg)

    def fp(self, image: np.ndarray) -> np.ndarray:
        self._astra.data2d.store(self._vid, np.ascontiguousarray(image, np.float32))
        self._astra.algorithm.run(self._algorithms["FP"])
        return np.array(self._astra.data2d.get_shared(self._sid))

    def bp(self, sinogram: np.ndarray) -> np.ndarray:
        self._astra.data2d.store(self._sid, np.ascontiguousarray(sinogram, np.float32))
        self._astra.algorithm.run(self._algorithms["BP"])
        return np.array(self._astra.data2d.get_shared(self._vid))

    def close(self) -> None:
        for aid in self._algorithms.values():
            self._astra.algorithm.delete(aid)
        self._astra.data2d.delete([self._vid, self._sid])
        self._astra.projector.delete(self._pid)
        self._algorithms = {}

    def __enter__(self) -> Session2D:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
