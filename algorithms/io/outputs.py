"""Result artifacts of the contract (§3): volume.h5, segmentation.h5, convergence.json, any JSON.

Every writer is atomic (temporary file in the same folder + ``os.replace``), so a reader never
sees half an artifact, and the dataset names, dtypes and attributes are those of the contract.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from algorithms.io._atomic import atomic_write_path

PathLike = str | os.PathLike[str]


def to_json_safe(obj: Any) -> Any:
    """Recursively turn numpy/torch scalars and arrays into plain JSON values (NaN/Inf -> None)."""
    if hasattr(obj, "detach"):  # torch tensor
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, Mapping):
        return {str(k): to_json_safe(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return to_json_safe(obj.tolist())
    if isinstance(obj, list | tuple):
        return [to_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented UTF-8 JSON (numpy values converted, NaN written as null)."""
    final = Path(path)
    text = json.dumps(to_json_safe(obj), indent=2, allow_nan=False)
    with atomic_write_path(final) as tmp:
        tmp.write_text(text + "\n", encoding="utf-8")
    return final


def _as_numpy(x: Any, dtype: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.ascontiguousarray(np.asarray(x), dtype=dtype)


def _voxel_size_from(geometry_json: Mapping[str, Any] | None, ndim: int) -> list[float]:
    vol = (geometry_json or {}).get("volume") or {}
    vs = vol.get("voxel_size", 1.0)
    if isinstance(vs, list | tuple):
        return [float(v) for v in vs]
    return [float(vs)] * ndim


PLAIN_TEXT_ATTRS = ("units", "algorithm", "algorithm_version")


def _attr_value(key: str, value: Any) -> str:
    """Attributes are JSON text, except the plain-text names (``algorithm``, ...) in every file."""
    if key in PLAIN_TEXT_ATTRS and isinstance(value, str):
        return value
    return json.dumps(to_json_safe(value))


class NonFiniteResult(ArithmeticError):
    """An algorithm produced NaN or Inf values: the result is not written."""


def write_volume(
    path: PathLike,
    volume: Any,
    geometry_json: Mapping[str, Any] | None,
    algorithm: str,
    algorithm_version: str,
    params: Mapping[str, Any] | None = None,
    units: str | None = None,
    voxel_size: Sequence[float] | None = None,
    extra_attrs: Mapping[str, Any] | None = None,
) -> Path:
    """``volume.h5``: ``/volume`` float32 (ny, nx) or (nz, ny, nx), attenuation per unit length.

    Attributes: ``voxel_size`` (per axis, from the geometry's volume unless given), ``units``
    (from the geometry unless given), ``algorithm``, ``algorithm_version``, ``params`` (JSON) and
    ``geometry`` (JSON). ``extra_attrs`` are stored as JSON strings (e.g. ``center_offset_used``).
    """
    vol = _as_numpy(volume, np.float32)
    if vol.ndim not in (2, 3):
        raise ValueError(f"a volume has 2 or 3 axes, got shape {vol.shape}")
    finite = np.isfinite(vol)
    if not finite.all():  # never hand out a NaN volume as a result
        bad = int(vol.size - np.count_nonzero(finite))
        raise NonFiniteResult(
            f"the reconstruction has {bad} NaN or Inf voxels of {vol.size} (the arithmetic "
            "overflowed or diverged); nothing was written"
        )
    geo = dict(geometry_json or {})
    sizes = list(voxel_size) if voxel_size is not None else _voxel_size_from(geo, vol.ndim)
    final = Path(path)
    with atomic_write_path(final) as tmp, h5py.File(tmp, "w") as f:
        f.create_dataset("volume", data=vol, compression="gzip", compression_opts=4)
        f.attrs["voxel_size"] = np.asarray(sizes, dtype=np.float64)
        f.attrs["units"] = str(units or geo.get("units", "mm"))
        f.attrs["algorithm"] = algorithm
        f.attrs["algorithm_version"] = algorithm_version
        f.attrs["params"] = json.dumps(to_json_safe(dict(params or {})))
        f.attrs["geometry"] = json.dumps(to_json_safe(geo))
        for key, value in (extra_attrs or {}).items():
            f.attrs[key] = _attr_value(key, value)
    return final


def read_volume(path: PathLike) -> tuple[np.ndarray, dict[str, Any]]:
    """The ``/volume`` array and its attributes (JSON attributes decoded) of a volume.h5."""
    with h5py.File(path, "r") as f:
        vol = np.asarray(f["volume"][()])
        attrs: dict[str, Any] = {}
        for key, value in f.attrs.items():
            if isinstance(value, bytes):
                value = value.decode()
            if isinstance(value, str) and key not in PLAIN_TEXT_ATTRS:
                try:
                    value = json.loads(value)
                except json.JSONDecodeError:
                    pass
            elif isinstance(value, np.ndarray):
                value = value.tolist()
            attrs[key] = value
    return vol, attrs


def write_segmentation(
    path: PathLike,
    labels: Any,
    attenuations: Any,
    volume: Any | None = None,
    geometry_json: Mapping[str, Any] | None = None,
    extra_attrs: Mapping[str, Any] | None = None,
) -> Path:
    """``segmentation.h5``: ``/labels`` uint8 (0 = background), ``/attenuations`` float32 per label,
    ``/volume`` the piecewise-constant attenuation image (``attenuations[labels]`` when not given).
    """
    lab = _as_numpy(labels, np.int64)
    if lab.min(initial=0) < 0 or lab.max(initial=0) > 255:
        raise ValueError("labels must lie in 0..255 to be stored as uint8")
    mu = _as_numpy(attenuations, np.float32).ravel()
    if lab.size and lab.max() >= mu.size:
        raise ValueError(f"label {int(lab.max())} has no attenuation (got {mu.size} values)")
    img = mu[lab] if volume is None else _as_numpy(volume, np.float32)
    if img.shape != lab.shape:
        raise ValueError(f"volume shape {img.shape} differs from the labels' {lab.shape}")
    final = Path(path)
    with atomic_write_path(final) as tmp, h5py.File(tmp, "w") as f:
        f.create_dataset("labels", data=lab.astype(np.uint8), compression="gzip")
        f.create_dataset("attenuations", data=mu)
        f.create_dataset("volume", data=img.astype(np.float32), compression="gzip")
        if geometry_json is not None:
            f.attrs["geometry"] = json.dumps(to_json_safe(dict(geometry_json)))
            f.attrs["voxel_size"] = np.asarray(_voxel_size_from(geometry_json, lab.ndim))
            f.attrs["units"] = str(geometry_json.get("units", "mm"))
        for key, value in (extra_attrs or {}).items():
            f.attrs[key] = _attr_value(key, value)
    return final


def write_convergence(path: PathLike, records: Sequence[Mapping[str, Any]], **summary: Any) -> Path:
    """``convergence.json``: ``{"records": [per-iteration dicts], **summary}``.

    Records hold what the method tracks (``iteration``, ``residual``, ``objective``, ...); the
    summary adds run-level figures (``iterations``, ``stopped_early``, ``seconds``, ...).
    """
    return write_json(path, {"records": [dict(r) for r in records], **summary})
