"""Reading input datasets (contract §2): APS Data Exchange, NeXus NXtomo, spectral Data Exchange, .npy + JSON.

``load_dataset`` returns line integrals as float32 with the geometry that goes with them:

- Data Exchange: ``/exchange/data`` (angles, rows, cols), ``/exchange/theta`` in degrees (radians
  with ``units="rad"``, converted). With ``/exchange/data_white`` and ``/exchange/data_dark`` the
  data are raw intensities and get flat/dark correction and -log. Spectral: (bins, angles, rows,
  cols) + ``/exchange/energy_kev``.
- NXtomo: ``data``, ``rotation_angle`` and ``image_key`` under any NXtomo entry (paths can be
  overridden); key 0 frames are projections, 1 flats, 2 darks, 3 (invalid) and -1 (alignment)
  are ignored.
- ``.npy`` with the geometry JSON beside it (``X.json`` or ``X.geometry.json``); with a 2D geometry
  a 3D array is (angles, 1, det) or spectral (bins, angles, det), see ``_fit_npy_layout``.

Geometry precedence: the ``geometry`` argument (the request / command line) > ``/tomoseg/geometry``
in the file > a default ``parallel2d`` (rows == 1) or ``parallel3d`` with the file's angles, unit
spacing and a centred axis. ``center_offset: "auto"`` is estimated (``meta["center_offset_used"]``).

Reads are lazy: only the requested ``rows`` slab (and, for NXtomo, the frames with key 0) is read
with h5py slicing. Every problem raises ``DatasetError`` naming it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np

from algorithms.geometry import Cone3D, Geometry, Parallel3D, VolumeGrid
from algorithms.geometry_schema import GeometrySpec, geometry_to_json, parse_geometry
from algorithms.io.blocks import BLOCK_ELEMENTS, first_non_finite, max_abs

PathLike = str | os.PathLike[str]
DatasetKind = Literal["projections", "spectral"]

DEFAULT_MAX_BYTES = 8 * 1024**3
MAX_BYTES_ENV = "TOMOSEG_MAX_DATASET_BYTES"
SUPPORTED_KINDS = "fiu"  # float, signed and unsigned integers (numpy dtype.kind)
MAX_LIST_VALUES = 1_000_000  # angles, energies, image keys: one value per frame at most
MAX_FIELD_FRAMES = 65_536  # flat or dark frames in one stack (a declared shape costs nothing)
MAX_SIDE_BYTES = 1024 * 1024  # a geometry JSON beside a .npy (as the API's geometry field)
# flats/darks up to this (read as float64) are checked whole by inspect_dataset
INSPECT_FIELD_BYTES = 64 * 1024**2
SIZE_UNITS = (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3))
NXTOMO_DEFAULT_PATHS = {
    "data": ("data/data", "instrument/detector/data"),
    "rotation_angle": ("data/rotation_angle", "sample/rotation_angle"),
    "image_key": ("data/image_key", "instrument/detector/image_key"),
}


class DatasetError(ValueError):
    """A dataset cannot be used; the message names the problem (and the dataset path inside the file)."""


@dataclass
class Dataset:
    """Line integrals and their geometry.

    ``data``: float32, (angles, det) for 2D geometries, (angles, rows, cols) for 3D ones, with a
    leading bins axis when ``kind == "spectral"``. With a ``rows`` slab, ``data`` holds only those
    detector rows and ``geometry`` is the slab's (det_rows and the volume's z cut to the slab).
    ``geometry_json``: the geometry actually used (centre offset resolved).
    ``meta``: ``format``, ``path``, ``geometry_source`` (request/file/default), ``rows``,
    ``center_offset_used``, ``preprocessed`` (flat/dark + -log applied), ``full_shape``.
    """

    data: np.ndarray
    geometry: Geometry
    geometry_json: dict[str, Any]
    kind: DatasetKind = "projections"
    energies_kev: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)


def max_dataset_bytes() -> int:
    """The size bound for one read: ``TOMOSEG_MAX_DATASET_BYTES`` or 8 GiB."""
    raw = os.environ.get(MAX_BYTES_ENV)
    if raw is None:
        return DEFAULT_MAX_BYTES
    try:
        return int(float(raw))
    except ValueError:
        raise DatasetError(f"{MAX_BYTES_ENV}={raw!r} is not a number of bytes") from None


# ----------------------------------------------------------------------------- low-level source
@dataclass
class _Source:
    """Where the projections are inside a file, before anything large is read."""

    format: str
    data: Any  # h5py.Dataset or np.memmap, layout (…, angles, rows, cols) (+ bins first)
    data_name: str
    angles_deg: np.ndarray | None
    geometry_in_file: dict[str, Any] | DatasetError | None  # an error: raised only if used
    white: Any = None
    dark: Any = None
    frame_index: np.ndarray | None = None  # NXtomo: frames with image_key 0
    energies_kev: np.ndarray | None = None
    file: h5py.File | None = None
    stored_shape: tuple[int, ...] | None = None  # .npy: the array's own shape, for messages
    angle_name: str = "angles"  # where angles_deg came from, for messages
    angle_units_given: bool = True  # False: the angle dataset had no ``units`` attribute
    notes: tuple[str, ...] = ()  # warnings found while opening (e.g. several NXtomo entries)
    geometry_where: str = ""  # where geometry_in_file came from, for messages


def _format_bytes(n: int) -> str:
    """A size for messages in the largest unit that still reads >= 1: 512 bytes, 3.07 kB, 8.59 GB."""
    for unit, scale in SIZE_UNITS:
        if round(n / scale, 2) >= 1:
            return f"{n / scale:.2f} {unit}"
    return f"{n} bytes"


def _check_finite(arr: np.ndarray, name: str) -> None:
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise DatasetError(f"{name} contains {bad} NaN or Inf values")


# Line integrals are dimensionless (-ln of a transmission, rarely above 20): beyond this the data
# are not line integrals or were scaled by mistake, and float32 sums of their squares overflow
# inside the solvers (NaN volumes).
MAX_LINE_INTEGRAL = 1e9
# A float32 transmission resolves line integrals down to about 6e-8; far below, the squared norms
# of the solvers underflow (CGLS returned zeros with "iterations": 0 on data x 1e-25).
MIN_LINE_INTEGRAL = 1e-10


def _check_magnitude(peak: float, name: str, lower: bool = True) -> None:
    """``peak`` = max |data| within the bounds; ``lower`` False checks only the upper one."""
    if lower and 0 < peak < MIN_LINE_INTEGRAL:
        raise DatasetError(
            f"{name} holds values of at most {peak:.3g}; nonzero line integrals below "
            f"{MIN_LINE_INTEGRAL:.0e} are beneath any measurable attenuation and underflow float32 "
            "inside the solvers (zero volumes): rescale the data"
        )
    if peak > MAX_LINE_INTEGRAL:
        raise DatasetError(
            f"{name} holds values up to {peak:.3g}; line integrals (-ln of a transmission) "
            f"beyond {MAX_LINE_INTEGRAL:.0e} cannot be reconstructed in float32: rescale the "
            "data (raw counts need their flat and dark fields)"
        )


def _check_dtype(dtype: np.dtype, name: str) -> None:
    if dtype.kind not in SUPPORTED_KINDS or dtype.itemsize > 8:
        raise DatasetError(f"{name} has unsupported dtype {dtype}; expected float or integer data")


def _units_attr(ds: Any) -> str:
    raw = getattr(ds, "attrs", {}).get("units", "")
    if isinstance(raw, np.ndarray):  # a one-element array attribute
        raw = raw.ravel()[0] if raw.size == 1 else ""
    return (raw.decode() if isinstance(raw, bytes) else str(raw)).strip().lower()


def _read_numbers(ds: Any, name: str, unit: str) -> np.ndarray:
    """``ds`` as a 1D float64 array; strings or compound data are a DatasetError, not a ValueError."""
    if not isinstance(ds, h5py.Dataset):
        raise DatasetError(f"{name} is not a dataset")
    if ds.size is None or ds.size > MAX_LIST_VALUES:  # checked before reading: declared is free
        raise DatasetError(f"{name} holds {ds.size} values; at most {MAX_LIST_VALUES}")
    raw = np.asarray(ds[()])
    if raw.dtype.kind not in SUPPORTED_KINDS:
        raise DatasetError(f"{name} must hold numbers ({unit}), got dtype {raw.dtype}")
    return raw.astype(np.float64).ravel()


def _read_angles(ds: Any, name: str) -> tuple[np.ndarray, str]:
    """Angles in degrees and the unit they are stored in: a ``units`` attribute starting with
    "rad" (rad, radian, radians) is converted, anything else (or none) is taken as degrees."""
    unit = "radians" if _units_attr(ds).startswith("rad") else "degrees"
    angles = _read_numbers(ds, name, unit)
    return (np.rad2deg(angles) if unit == "radians" else angles), unit


def _check_finite_angles(angles: np.ndarray, name: str, unit: str) -> None:
    bad = int(np.count_nonzero(~np.isfinite(angles)))
    if bad:
        raise DatasetError(
            f"{name} must hold numbers ({unit}), not NaN or Inf ({bad} of {angles.size} values)"
        )


def _read_geometry_attr(f: h5py.File) -> dict[str, Any] | DatasetError | None:
    """The file's /tomoseg/geometry, or the error that makes it unusable: raised only when it
    is the geometry used (a geometry given with the request overrides a broken one)."""
    if "tomoseg/geometry" not in f:
        return None
    node = f["tomoseg/geometry"]
    if not isinstance(node, h5py.Dataset) or node.shape not in ((), (1,)):
        shape = getattr(node, "shape", "a group")
        return DatasetError(f"/tomoseg/geometry must be a scalar string dataset, got {shape}")
    raw = node[()]
    if isinstance(raw, np.ndarray):  # a one-element array, a common writer habit
        raw = raw.ravel()[0]
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    try:
        parsed = json.loads(str(raw))
    except json.JSONDecodeError as exc:
        return DatasetError(f"/tomoseg/geometry is not valid JSON: {exc}")
    except RecursionError:
        return DatasetError("/tomoseg/geometry is nested too deeply to be a geometry")
    if not isinstance(parsed, dict):
        return DatasetError("/tomoseg/geometry must hold a JSON object")
    return parsed


def _open_hdf5(path: Path) -> h5py.File:
    try:
        is_h5 = h5py.is_hdf5(path)
    except OSError as exc:
        raise DatasetError(f"cannot read {path.name}: {exc}") from None
    if not is_h5:
        raise DatasetError(f"{path.name} is not an HDF5 file (nor a .npy array)")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path.name} is a truncated or corrupt HDF5 file ({exc})") from None


def _find_nxtomo_entry(f: h5py.File) -> h5py.Group | None:
    """The first NXtomo group in visiting order (the one every reader here uses)."""
    found = _nxtomo_entries(f)
    return found[0] if found else None


def _nxtomo_entries(f: h5py.File) -> list[h5py.Group]:
    """Every NXtomo group of the file, in h5py's visiting order (by name)."""
    found: list[h5py.Group] = []

    def visit(name: str, obj: Any) -> None:
        if not isinstance(obj, h5py.Group):
            return
        definition = obj.get("definition")
        text = ""
        if isinstance(definition, h5py.Dataset):
            raw = definition[()]
            text = raw.decode() if isinstance(raw, bytes) else str(raw)
        elif "definition" in obj.attrs:  # some writers put it in an attribute
            raw = obj.attrs["definition"]
            text = raw.decode() if isinstance(raw, bytes) else str(raw)
        nx_class = obj.attrs.get("NX_class", b"")
        nx_class = nx_class.decode() if isinstance(nx_class, bytes) else str(nx_class)
        if text.strip() == "NXtomo" or nx_class == "NXtomo":
            found.append(obj)

    f.visititems(visit)
    return found


def _nx_get(entry: h5py.Group, key: str, overrides: dict[str, str] | None) -> Any:
    candidates = (overrides[key],) if overrides and key in overrides else NXTOMO_DEFAULT_PATHS[key]
    for rel in candidates:
        target = entry.file.get(rel) if rel.startswith("/") else entry.get(rel)
        if isinstance(target, h5py.Dataset):
            return target
    raise DatasetError(
        f"NXtomo entry {entry.name} has no {key} (looked at {', '.join(candidates)})"
    )


def projection_dataset(f: h5py.File) -> h5py.Dataset:
    """The HDF5 dataset of the projections (raw frames included), found as ``load_dataset`` does."""
    if "exchange/data" in f:
        data = f["exchange/data"]
        if not isinstance(data, h5py.Dataset):
            raise DatasetError("/exchange/data is not a dataset")
        return data
    entry = _find_nxtomo_entry(f)
    if entry is None:
        raise DatasetError("no projection data: expected /exchange/data or an NXtomo entry")
    return _nx_get(entry, "data", None)


def frames_read(f: h5py.File) -> np.ndarray | None:
    """Indices of the frames of ``projection_dataset(f)`` a reader uses (NXtomo: image_key 0, 1
    and 2; invalid and alignment frames are never read), or None when every frame is."""
    if "exchange/data" in f:
        return None
    entry = _find_nxtomo_entry(f)
    if entry is None:
        return None
    keys_ds = _nx_get(entry, "image_key", None)
    keys = _read_numbers(keys_ds, str(keys_ds.name), "image keys").astype(np.int64)
    return np.nonzero(np.isin(keys, (0, 1, 2)))[0]


def _open_source(path: Path, nxtomo_paths: dict[str, str] | None = None) -> _Source:
    if not path.exists():
        raise DatasetError(f"{path} does not exist")
    if path.suffix == ".npy":
        return _open_npy(path)
    f = _open_hdf5(path)
    try:
        geometry_in_file = _read_geometry_attr(f)
        if "exchange/data" in f:
            return _open_exchange(f, geometry_in_file)
        entry = _find_nxtomo_entry(f)
        if entry is not None or nxtomo_paths:
            return _open_nxtomo(f, entry, geometry_in_file, nxtomo_paths)
        raise DatasetError(
            f"{path.name} has no /exchange/data and no NXtomo entry: missing dataset"
        )
    except DatasetError:
        f.close()
        raise
    except (OSError, KeyError, RuntimeError) as exc:
        f.close()
        raise DatasetError(f"{path.name} is a truncated or corrupt HDF5 file ({exc})") from None


def _open_npy(path: Path) -> _Source:
    with open(path, "rb") as fh:
        if fh.read(6) != b"\x93NUMPY":  # np.load would try (and refuse) unpickling it
            raise DatasetError(f"{path.name} is not a .npy array (no NumPy header)")
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise DatasetError(f"{path.name} is not a readable .npy array ({exc})") from None
    side = geometry_side_file(path)
    where = f"{side.name} beside {path.name}" if side is not None else ""
    geometry = _read_side_geometry(side, where) if side is not None else None
    data = arr[:, None, :] if arr.ndim == 2 else arr  # (angles, det) -> (angles, 1, det), a view
    shape = tuple(int(n) for n in arr.shape)
    return _Source("npy", data, path.name, None, geometry, stored_shape=shape, geometry_where=where)


def _read_side_geometry(side: Path, where: str) -> dict[str, Any] | DatasetError:
    """The side file's JSON object, or the error that makes it unusable (raised only if used)."""
    if not side.is_file() or side.stat().st_size > MAX_SIDE_BYTES:  # no FIFO, device or giant
        return DatasetError(
            f"{where} must be a regular JSON file of at most {_format_bytes(MAX_SIDE_BYTES)}"
        )
    try:
        geometry = json.loads(side.read_bytes()[: MAX_SIDE_BYTES + 1].decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        return DatasetError(f"{where} is not valid JSON: {exc}")
    if not isinstance(geometry, dict):
        return DatasetError(f"{where} must hold a JSON object")
    return geometry


def geometry_side_file(path: Path) -> Path | None:
    """The geometry JSON beside a ``.npy`` (``X.json``, else ``X.geometry.json``), if any: the
    path as named (a link is the caller's to check), without opening it."""
    for side in (path.with_suffix(".json"), path.with_name(path.stem + ".geometry.json")):
        if side.exists() or side.is_symlink():
            return side
    return None


def _fit_npy_layout(src: _Source, spec: GeometrySpec) -> _Source:
    """A 3D ``.npy`` with a 2D geometry: one sinogram in the Data Exchange layout (angles, 1, det)
    when its middle axis is 1 and its first axis holds the geometry's angles, otherwise spectral
    sinograms (bins, angles, det). Decided here, once the geometry actually used is known."""
    if src.stored_shape is None or len(src.stored_shape) != 3 or len(spec.data_shape) != 2:
        return src
    n_angles, middle = src.stored_shape[0], src.stored_shape[1]
    if middle == 1 and n_angles == spec.data_shape[0]:
        return src
    return replace(src, data=src.data[:, :, None, :])


def _check_energies(f: h5py.File, energies: np.ndarray, data_shape: tuple[int, ...]) -> None:
    """Spectral bins: /exchange/energy_kev one positive value per bin of 4D data, and the
    optional /exchange/energy_edges_kev bins + 1 increasing values around the centres."""
    if len(data_shape) != 4:
        raise DatasetError(
            f"/exchange/energy_kev is given but /exchange/data has shape {data_shape}; "
            "spectral data are (bins, angles, rows, cols)"
        )
    if energies.size != data_shape[0]:
        raise DatasetError(
            f"/exchange/energy_kev has {energies.size} values but /exchange/data has "
            f"{data_shape[0]} bins"
        )
    if not np.all(np.isfinite(energies)) or np.any(energies <= 0):
        raise DatasetError("/exchange/energy_kev must hold positive finite energies (keV)")
    if "exchange/energy_edges_kev" not in f:
        return
    edges = _read_numbers(f["exchange/energy_edges_kev"], "/exchange/energy_edges_kev", "keV")
    if edges.size != energies.size + 1:
        raise DatasetError(
            f"/exchange/energy_edges_kev has {edges.size} values; {energies.size} bins need "
            f"{energies.size + 1}"
        )
    if not np.all(np.isfinite(edges)) or np.any(np.diff(edges) <= 0):
        raise DatasetError("/exchange/energy_edges_kev must be finite and increasing")
    if np.any(energies < edges[:-1]) or np.any(energies > edges[1:]):
        raise DatasetError(
            "/exchange/energy_kev must lie inside its bins (energy_edges_kev[k] <= energy_kev[k] "
            "<= energy_edges_kev[k + 1])"
        )


def _check_virtual(dset: h5py.Dataset) -> None:
    """A virtual dataset mapping a virtual dataset of its own file makes HDF5 recurse until
    the process dies: refused before it is read."""
    from algorithms.io.h5refs import VirtualCycle, check_virtual_sources

    try:
        check_virtual_sources(dset)
    except VirtualCycle as exc:
        raise DatasetError(str(exc)) from None


def _open_exchange(f: h5py.File, geometry_in_file: dict[str, Any] | DatasetError | None) -> _Source:
    data = f["exchange/data"]
    if not isinstance(data, h5py.Dataset):
        raise DatasetError("/exchange/data is not a dataset")
    if data.shape is None:
        raise DatasetError("/exchange/data has an empty (null) dataspace")
    _check_virtual(data)
    theta = None
    if "exchange/theta" in f:
        theta, unit = _read_angles(f["exchange/theta"], "/exchange/theta")
        _check_finite_angles(theta, "/exchange/theta", unit)
    energies = None
    if "exchange/energy_kev" in f:
        energies = _read_numbers(f["exchange/energy_kev"], "/exchange/energy_kev", "keV")
        _check_energies(f, energies, data.shape)
    white = f.get("exchange/data_white")
    dark = f.get("exchange/data_dark")
    for field_ref in (white, dark):
        if isinstance(field_ref, h5py.Dataset):
            _check_virtual(field_ref)
    if (white is None) != (dark is None):
        missing = "data_dark" if dark is None else "data_white"
        raise DatasetError(f"/exchange/{missing} is missing (raw data need both flats and darks)")
    for name, ref in (("data_white", white), ("data_dark", dark)):
        if ref is not None and (
            not isinstance(ref, h5py.Dataset) or ref.ndim not in (data.ndim - 1, data.ndim)
        ):
            shape = getattr(ref, "shape", "a group")
            raise DatasetError(
                f"/exchange/{name} has shape {shape}; expected frames shaped like /exchange/data's"
            )
        if ref is not None and (
            ref.shape[-2:] != data.shape[-2:]
            or (data.ndim == 4 and ref.ndim == 4 and ref.shape[0] != data.shape[0])
        ):
            raise DatasetError(
                f"/exchange/{name} has shape {ref.shape}, which does not match /exchange/data "
                f"{data.shape}: its frames must be (rows, cols) = {data.shape[-2:]}"
                + (f" with {data.shape[0]} bins" if data.ndim == 4 else "")
            )
        if ref is not None and ref.ndim == data.ndim and ref.shape[-3] > MAX_FIELD_FRAMES:
            raise DatasetError(
                f"/exchange/{name} has {ref.shape[-3]} frames; at most {MAX_FIELD_FRAMES}"
            )
    return _Source(
        "spectral" if (energies is not None or data.ndim == 4) else "dxchange",
        data,
        "/exchange/data",
        theta,
        geometry_in_file,
        white=white,
        dark=dark,
        energies_kev=energies,
        file=f,
        angle_name="/exchange/theta",
        angle_units_given=theta is None or bool(_units_attr(f["exchange/theta"])),
    )


def _open_nxtomo(
    f: h5py.File,
    entry: h5py.Group | None,
    geometry_in_file: dict[str, Any] | DatasetError | None,
    overrides: dict[str, str] | None,
) -> _Source:
    root = entry if entry is not None else f["/"]
    data = _nx_get(root, "data", overrides)
    angles_ds = _nx_get(root, "rotation_angle", overrides)
    keys_ds = _nx_get(root, "image_key", overrides)
    if data.shape is None:
        raise DatasetError(f"NXtomo {data.name} has an empty (null) dataspace")
    _check_virtual(data)
    keys = _read_numbers(keys_ds, keys_ds.name, "image keys").astype(np.int64)
    angles, unit = _read_angles(angles_ds, angles_ds.name)
    if data.ndim != 3:
        raise DatasetError(
            f"NXtomo {data.name} must be (frames, rows, cols), got shape {data.shape}"
        )
    if len(keys) != data.shape[0] or len(angles) != data.shape[0]:
        raise DatasetError(
            f"NXtomo {data.name} has {data.shape[0]} frames but image_key has {len(keys)} and "
            f"rotation_angle {len(angles)}"
        )
    proj = np.nonzero(keys == 0)[0]
    _check_finite_angles(angles[proj], angles_ds.name, unit)  # flats/darks may carry NaN angles
    flats = np.nonzero(keys == 1)[0]
    darks = np.nonzero(keys == 2)[0]
    if (len(flats) == 0) != (len(darks) == 0):
        has, lacks = ("flats (image_key 1)", "darks (image_key 2)")[:: 1 if len(flats) else -1]
        raise DatasetError(f"NXtomo {keys_ds.name} has {has} but no {lacks}: give both or neither")
    unknown = sorted(set(np.unique(keys).tolist()) - {-1, 0, 1, 2, 3, 4})
    key_notes: tuple[str, ...] = ()
    if unknown:  # NXtomo's 0-4 and the contract's -1 (alignment); others nobody said how to use
        key_notes = (
            f"{keys_ds.name} holds keys {unknown} that NXtomo does not define; those "
            f"{int(np.isin(keys, unknown).sum())} frames were ignored",
        )
    return _Source(
        "nxtomo",
        data,
        data.name,
        angles[proj],
        geometry_in_file,
        white=("frames", flats) if len(flats) else None,
        dark=("frames", darks) if len(darks) else None,
        frame_index=proj,
        file=f,
        angle_name=str(angles_ds.name),
        angle_units_given=bool(_units_attr(angles_ds)),
        notes=_other_entries_note(f, root) + key_notes,
    )


def _other_entries_note(f: h5py.File, read: h5py.Group) -> tuple[str, ...]:
    """A warning when the file holds NXtomo entries beside the one read (several scans)."""
    others = [g.name for g in _nxtomo_entries(f) if g.name != read.name]
    if not others:
        return ()
    shown = ", ".join(others[:5]) + (", …" if len(others) > 5 else "")
    return (
        f"the file has {len(others) + 1} NXtomo entries; only {read.name} is read (also there: "
        f"{shown}); write one scan per file to reconstruct the others",
    )


# ----------------------------------------------------------------------------- geometry
def _frames_shape(src: _Source) -> tuple[int, ...]:
    """(…bins, angles, rows, cols) of the projections (NXtomo: key-0 frames only)."""
    shape = tuple(int(n) for n in src.data.shape)
    if src.frame_index is not None:
        shape = (len(src.frame_index), *shape[1:])
    return shape


def _spec_from(geometry: dict[str, Any] | str | GeometrySpec, where: str) -> GeometrySpec:
    if isinstance(geometry, GeometrySpec):
        return geometry
    from pydantic import ValidationError

    try:
        return parse_geometry(geometry)
    except ValidationError as exc:
        parts = []
        for err in exc.errors()[:3]:
            loc = ".".join(str(x) for x in err.get("loc", ()))
            parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
        raise DatasetError(f"invalid geometry ({where}): {'; '.join(parts)}") from None
    except (ValueError, TypeError) as exc:
        raise DatasetError(f"invalid geometry ({where}): {exc}") from None


def _check_file_angles(spec: GeometrySpec, src: _Source) -> None:
    """A file whose own geometry and angle dataset disagree is inconsistent: say so rather than
    pick one (a geometry given with the request may override both deliberately)."""
    if src.angles_deg is None:
        return
    geometry_angles = np.asarray(spec.angle_list_deg(), dtype=np.float64)
    if geometry_angles.size != src.angles_deg.size:
        return  # the shape check names the count mismatch
    if np.max(np.abs(geometry_angles - src.angles_deg)) > 1e-3:
        worst = int(np.argmax(np.abs(geometry_angles - src.angles_deg)))
        raise DatasetError(
            f"/tomoseg/geometry's angles_deg and the file's {src.angle_name} disagree (angle "
            f"{worst}: {geometry_angles[worst]:g} vs {src.angles_deg[worst]:g} degrees); fix the "
            "file, or give a geometry with the request to override both"
        )


def _default_spec(src: _Source, shape: tuple[int, ...]) -> GeometrySpec:
    if src.angles_deg is None:
        raise DatasetError(
            f"missing dataset /exchange/theta (angles) and no geometry given for {src.data_name}"
        )
    rows, cols = shape[-2], shape[-1]
    body: dict[str, Any] = {"version": 1, "angles_deg": [float(a) for a in src.angles_deg]}
    if rows == 1:
        body.update(type="parallel2d", detector={"count": cols, "spacing": 1.0})
    else:
        body.update(type="parallel3d", detector={"rows": rows, "cols": cols, "spacing": [1.0, 1.0]})
    return _spec_from(body, "default from the file's angles")


def _select_spec(
    src: _Source, shape: tuple[int, ...], geometry: dict[str, Any] | str | GeometrySpec | None
) -> tuple[GeometrySpec, str]:
    if shape[-3] == 0 or (src.angles_deg is not None and len(src.angles_deg) == 0):
        raise DatasetError(f"{src.data_name} holds no projections: empty angle list")
    if geometry is not None:
        return _spec_from(geometry, "given with the request"), "request"
    if isinstance(src.geometry_in_file, DatasetError):
        raise src.geometry_in_file
    if src.geometry_in_file is not None:
        spec = _spec_from(
            src.geometry_in_file, src.geometry_where or "/tomoseg/geometry in the file"
        )
        _check_file_angles(spec, src)
        return spec, "file"
    if src.format == "npy":
        stem = Path(src.data_name).stem
        raise DatasetError(
            f"{src.data_name} needs its geometry JSON beside it ({stem}.json or "
            f"{stem}.geometry.json)"
        )
    return _default_spec(src, shape), "default"


def _check_shape(spec: GeometrySpec, shape: tuple[int, ...], src: _Source) -> None:
    n_angles, rows, cols = shape[-3:]
    if n_angles == 0:
        raise DatasetError(f"{src.data_name} holds no projections: empty angle list")
    if src.angles_deg is not None and len(src.angles_deg) != n_angles:
        raise DatasetError(
            f"{src.data_name} has {n_angles} projections but {src.angle_name} has "
            f"{len(src.angles_deg)} angles"
        )
    expected = spec.data_shape
    got = (n_angles, cols) if len(expected) == 2 else (n_angles, rows, cols)
    if len(expected) == 2 and rows != 1:
        raise DatasetError(
            f"{src.data_name} has {rows} detector rows but the geometry is {spec.type} (needs 1)"
        )
    if tuple(expected) != got:
        stored = src.stored_shape or shape  # .npy: not the view with added axes
        raise DatasetError(
            f"{src.data_name} shape {stored} disagrees with the {spec.type} geometry, "
            f"which expects (angles, {'rows, cols' if len(expected) == 3 else 'det'}) = {expected}"
        )


def _shape_and_spec(
    src: _Source, geometry: dict[str, Any] | str | GeometrySpec | None
) -> tuple[_Source, tuple[int, ...], GeometrySpec, str]:
    """The source laid out for its geometry, its (…bins, angles, rows, cols) shape, the geometry
    and where it came from; the shape is checked against the geometry."""
    shape = _frames_shape(src)
    if len(shape) not in (3, 4):
        layouts = "(angles, rows, cols) or (bins, angles, rows, cols)"
        if src.format == "npy":
            layouts = (
                "(angles, det), (angles, rows, cols), (bins, angles, det) or "
                "(bins, angles, rows, cols)"
            )
        raise DatasetError(f"{src.data_name} must be {layouts}, got {src.stored_shape or shape}")
    spec, source_of_geometry = _select_spec(src, shape, geometry)
    src = _fit_npy_layout(src, spec)
    shape = _frames_shape(src)
    _check_shape(spec, shape, src)
    return src, shape, spec, source_of_geometry


# ----------------------------------------------------------------------------- reading
def _read_frames(src: _Source, rows: tuple[int, int] | None) -> np.ndarray:
    """The projections (…bins, angles, rows, cols) restricted to ``rows``, as stored (dtype kept)."""
    r0, r1 = rows if rows is not None else (0, int(src.data.shape[-2]))
    if src.frame_index is not None:
        idx = src.frame_index
        if len(idx) and np.all(np.diff(idx) == 1):  # contiguous: one slice
            return np.asarray(src.data[int(idx[0]) : int(idx[-1]) + 1, r0:r1, :])
        return np.asarray(src.data[idx.tolist(), r0:r1, :]) if len(idx) else np.zeros((0,))
    return np.asarray(src.data[..., r0:r1, :])


def _field_name(src: _Source, which: str) -> str:
    if src.format == "nxtomo":
        kind, key = ("flat", 1) if which == "white" else ("dark", 2)
        return f"{src.data_name} {kind} stack (image_key {key})"
    return f"/exchange/data_{which}"


def _read_field(src: _Source, which: str, rows: tuple[int, int] | None) -> np.ndarray | None:
    """Mean flat or dark field over its frames, (…bins, rows, cols) float64.

    Checked here rather than in ``algorithms.preprocessing`` (which stays pure and cannot name
    the dataset): one NaN pixel would silently become a dead column of the reconstruction and an
    empty stack averages to NaN.
    """
    ref = src.white if which == "white" else src.dark
    if ref is None:
        return None
    name = _field_name(src, which)
    r0, r1 = rows if rows is not None else (0, int(src.data.shape[-2]))
    if isinstance(ref, tuple):  # NXtomo frame indices into the data
        n_frames = len(ref[1])

        def frames_at(lo: int, hi: int) -> np.ndarray:
            ids = ref[1][lo:hi]
            contiguous = len(ids) and int(ids[-1]) - int(ids[0]) + 1 == len(ids)
            picked = slice(int(ids[0]), int(ids[-1]) + 1) if contiguous else ids.tolist()
            return np.asarray(src.data[picked, r0:r1, :])

    elif ref.ndim == src.data.ndim - 1:  # a single frame without a frames axis
        n_frames = 1

        def frames_at(lo: int, hi: int) -> np.ndarray:
            return np.asarray(ref[..., r0:r1, :])[..., None, :, :]

    else:
        n_frames = int(ref.shape[-3])

        def frames_at(lo: int, hi: int) -> np.ndarray:
            return np.asarray(ref[..., lo:hi, r0:r1, :])

    if n_frames == 0:
        raise DatasetError(f"{name} holds no {'flat' if which == 'white' else 'dark'} frames")
    # the mean over frames block by block: memory stays bounded whatever the frame count
    per_frame = max(1, int(np.prod(src.data.shape[:-3], dtype=np.int64)) * (r1 - r0))
    step = max(1, BLOCK_ELEMENTS // (per_frame * int(src.data.shape[-1])))
    total: np.ndarray | None = None
    bad = 0
    for lo in range(0, n_frames, step):
        block = frames_at(lo, min(n_frames, lo + step))
        if block.dtype.kind not in SUPPORTED_KINDS:
            raise DatasetError(f"{name} must hold numbers, got dtype {block.dtype}")
        block = block.astype(np.float64)
        bad += int(block.size - np.count_nonzero(np.isfinite(block)))
        part = block.sum(axis=-3)
        total = part if total is None else total + part
    if bad:
        raise DatasetError(f"{name} contains NaN or Inf values ({bad} values)")
    assert total is not None
    return total / n_frames


def _inspect_fields(src: _Source) -> None:
    """Flats and darks checked whole when small (they usually are), otherwise on the leading
    detector rows that fit in ``INSPECT_FIELD_BYTES``; ``load_dataset`` checks all it reads."""
    n_rows, n_cols = int(src.data.shape[-2]), int(src.data.shape[-1])
    if src.white is None or src.dark is None:
        return
    rows = (0, int(min(n_rows, max(1, INSPECT_FIELD_BYTES // max(1, n_cols * 8)))))
    white, dark = _read_field(src, "white", rows), _read_field(src, "dark", rows)
    if white is not None and dark is not None and not np.any(white > dark):
        raise DatasetError(
            f"{_field_name(src, 'white')} is nowhere above {_field_name(src, 'dark')} (on the "
            f"detector rows {rows[0]}-{rows[1] - 1} checked): no transmission can be computed; "
            "were the flats and darks swapped or taken with the beam off?"
        )


def _flat_dark_log(raw: np.ndarray, white: np.ndarray, dark: np.ndarray) -> np.ndarray:
    """-log((I - D) / (F - D)) with non-positive transmissions clipped (``algorithms.preprocessing``).

    ``raw`` (…bins, angles, rows, cols); ``white`` / ``dark`` the mean fields (…bins, rows, cols).
    """
    from algorithms.preprocessing import flat_dark_correct, minus_log

    if raw.ndim == 4:  # spectral: one correction per energy bin
        return np.stack([_flat_dark_log(raw[b], white[b], dark[b]) for b in range(raw.shape[0])])
    return minus_log(flat_dark_correct(raw, white, dark))


SATURATED_FRACTION = 0.5  # a pixel at the integer maximum in this share of projections is stuck


def _repair_bad_pixels(
    data: np.ndarray, raw: np.ndarray, white: np.ndarray, dark: np.ndarray
) -> tuple[np.ndarray, list[str]]:
    """Detector pixels without usable signal, filled in from their row neighbours, and a note.

    A pixel whose flat is not above its dark (dead, or a dark brighter than the flat) has no
    transmission at all: -log clipped it to 13.8 in every view, a ring in the image and a
    column the centre estimate locked onto. One stuck at the integer maximum in most
    projections (saturated, while its flat is not) is as bad. Both are interpolated linearly
    along the detector row from the nearest good pixels, in every view (slab-independent).
    """
    dead = (np.asarray(white, np.float64) - np.asarray(dark, np.float64)) <= 0
    saturated = np.zeros_like(dead)
    if np.dtype(raw.dtype).kind in "iu":
        top = np.iinfo(raw.dtype).max
        share = np.mean(np.asarray(raw) == top, axis=-3)  # over the angles
        saturated = (share >= SATURATED_FRACTION) & (np.asarray(white) < top)
    bad = dead | saturated
    if not bad.any():
        return data, []
    out = np.array(data, dtype=np.float32, copy=True)  # (…bins, angles, rows, cols)
    for index in zip(*np.nonzero(bad.any(axis=-1)), strict=True):  # (…bins, row) with bad pixels
        mask = bad[index]
        if mask.all():
            continue  # a whole row without signal: nothing to interpolate from
        good, cols = np.nonzero(~mask)[0], np.nonzero(mask)[0]
        after = np.searchsorted(good, cols)  # index of the first good pixel right of each
        g_left = good[np.clip(after - 1, 0, len(good) - 1)]
        g_right = good[np.clip(after, 0, len(good) - 1)]
        g_left = np.where(after == 0, g_right, g_left)  # no good pixel on the left
        g_right = np.where(after == len(good), g_left, g_right)  # none on the right
        span = np.maximum(g_right - g_left, 1)
        w_right = np.where(g_right == g_left, 0.0, (cols - g_left) / span)
        block = out[(*index[:-1], slice(None), index[-1])]  # a view: (angles, cols)
        block[:, cols] = (1 - w_right) * block[:, g_left] + w_right * block[:, g_right]
    where = np.argwhere(bad)[0]
    note = (
        f"{int(bad.sum())} detector pixel(s) give no usable signal ({int(dead.sum())} with the "
        f"flat not above the dark, {int((saturated & ~dead).sum())} saturated in most "
        f"projections; the first at (row, col) {tuple(int(i) for i in where[-2:])}); they were "
        "filled in from their neighbours along the detector row"
    )
    return out, [note]


def _transmission_note(data: np.ndarray, name: str) -> list[str]:
    """Float data without flats that look like transmissions (air near 1), not line integrals."""
    if np.dtype(data.dtype).kind != "f" or data.size == 0:
        return []
    edges = np.asarray(data[..., [0, -1]], dtype=np.float64)
    low, high = float(np.min(data)), float(np.max(data))
    if low >= 0.0 and high <= 1.05 and float(np.median(edges)) > 0.9:
        return [
            f"{name} looks like transmissions (values in [0, 1], about 1 at the detector edges, "
            "where air is) rather than line integrals: take -log first, or give flats and darks"
        ]
    return []


def _com_center_offset(data: np.ndarray, geometry: Geometry) -> float:
    """Sinusoid fit of the projections' centres of mass, com(theta) = c + a cos + b sin: exact for
    parallel-beam line integrals over any arc, approximate for fan/cone beams."""
    sino = data if data.ndim == 2 else data.sum(axis=1)
    sino = np.clip(np.asarray(sino, dtype=np.float64), 0.0, None)
    mass = sino.sum(axis=1)
    keep = mass > 1e-9 * max(float(mass.max(initial=0.0)), 1e-300)
    t = geometry.angles_array()[keep]
    design = np.column_stack([np.ones_like(t), np.cos(t), np.sin(t)])
    # repeats of one view cannot fix the axis: c must be determined by the fit, i.e. (1, 0, 0)
    # must lie in the design's row space (3 distinct directions, or two views 180° apart)
    rank = np.linalg.matrix_rank(design) if len(t) else 0
    if rank == 0 or np.linalg.matrix_rank(np.vstack([design, [1.0, 0.0, 0.0]])) > rank:
        distinct = np.unique(np.round(np.mod(t, 2.0 * np.pi), 9)).size
        raise DatasetError(
            "cannot estimate the centre of rotation: it needs projections with signal at 3 or more "
            f"distinct angles, or two 180° apart; got {int(keep.sum())} of {len(keep)} at "
            f"{distinct} angle(s)"
        )
    u = np.arange(sino.shape[1]) - (sino.shape[1] - 1) / 2.0
    com = (sino[keep] @ u) / mass[keep]
    coef, *_ = np.linalg.lstsq(design, com, rcond=None)
    return float(coef[0])


def _estimate_center_offset(
    data: np.ndarray, geometry: Geometry
) -> tuple[float, str, float | None]:
    """Centre-of-rotation offset (detector pixels), the method used and its search range
    (``algorithms.preprocessing``; None for the centre of mass, which has none): Vo's Fourier
    method for parallel beams covering a half turn; for fan and cone beams over more than a half
    turn but less than a full one (short scans), conjugate rays; for full turns with the object
    cut at the detector edge (offset detectors), conjugate rays over nearly the whole detector;
    otherwise the centre-of-mass sinusoid fit (exact for parallel beams over any arc and,
    measured, for fan beams over a full turn, but 2 px off on a 230-degree fan short scan)."""
    from algorithms.preprocessing import estimate_center_offset

    if not float(np.max(data, initial=0.0)) > 0:
        raise DatasetError(
            "cannot estimate the centre of rotation: the projections hold no signal (no value "
            "above 0); give center_offset as a number"
        )
    columns = data.shape[-1]
    if _covers_full_turn(geometry) and _truncated(data):
        # an offset ("half-acquisition") detector: the object reaches past the short side, so
        # Vo's method and the centre of mass fail (18 px found for a true 24); conjugate rays
        # over nearly the whole detector do not
        wide = columns / 2.0 - 2.0
        try:
            offset = estimate_center_offset(data, geometry, search_range=wide, method="conjugate")
        except ValueError:
            pass
        else:
            kind = "parallel" if geometry.type in ("parallel2d", "parallel3d") else "fan"
            return float(offset), f"{kind}-conjugate", wide
    if geometry.type in ("parallel2d", "parallel3d"):
        try:
            return float(estimate_center_offset(data, geometry)), "vo-fourier", columns / 4.0
        except ValueError:
            pass  # e.g. less than a half turn of angles
    elif not _full_turn(geometry):
        try:
            return float(estimate_center_offset(data, geometry)), "fan-conjugate", columns / 4.0
        except ValueError:
            pass  # less than a half turn: no conjugate rays to compare
    return _com_center_offset(data, geometry), "centre-of-mass", None


def _centre_warnings(
    offset: float, method: str, search_range: float | None, data: np.ndarray
) -> list[str]:
    """Estimates to be wary of: said in ``meta["warnings"]``, since a wrong axis still
    reconstructs (blurred, with wrong values) and exits 0."""
    notes = []
    if method == "centre-of-mass" and _truncated(data):
        notes.append(
            "the centre of rotation was estimated from the projections' centres of mass, but "
            "the object reaches the detector's edge, where that estimate is biased; give "
            "center_offset (a full turn of angles lets the conjugate-ray estimate work)"
        )
    if search_range is not None and abs(offset) > search_range - 0.6:
        notes.append(
            f"the estimated centre offset {offset:.2f} px lies at the edge of the range searched "
            f"(±{search_range:.1f} px): the axis may lie further out; give center_offset"
        )
    return notes


TRUNCATION_LEVEL = 0.01  # an edge column above this fraction of the peak: the object is cut


def _truncated(data: np.ndarray) -> bool:
    """True when the object reaches the detector's edge (first or last column).

    On the detector profile averaged over views (and rows): noise averages out, so a faint
    holder crossing the edge (a few % of the peak) counts, and an object cut in only some
    views still lifts the mean at its edge.
    """
    arr = np.asarray(data, dtype=np.float64)
    if arr.size == 0:
        return False
    profile = arr.reshape(-1, arr.shape[-1]).mean(axis=0)
    peak = float(np.max(profile))
    if peak <= 0:
        return False
    return bool(max(profile[0], profile[-1]) > TRUNCATION_LEVEL * peak)


FULL_TURN_MAX_GAP = np.deg2rad(15.0)  # conjugate views are interpolated across gaps up to this


def _covers_full_turn(geometry: Geometry) -> bool:
    """True when the angles go round once with no gap over 15 degrees (a dropped view or an
    irregular list is fine for the conjugate-ray estimate, unlike ``_full_turn``'s even step)."""
    t = np.sort(np.mod(geometry.angles_array(), 2 * np.pi))
    if len(t) < 16:
        return False
    gaps = np.diff(np.append(t, t[0] + 2 * np.pi))
    return bool(gaps.max() <= FULL_TURN_MAX_GAP)


def _full_turn(geometry: Geometry) -> bool:
    """True when the angles cover 360 degrees (up to one step)."""
    t = np.sort(np.mod(geometry.angles_array(), 2 * np.pi))
    gaps = np.diff(np.append(t, t[0] + 2 * np.pi))
    return bool(gaps.max() <= 1.5 * np.median(gaps))


CENTER_PROBE_ROWS = 16


def _center_probe(
    src: _Source,
    spec: GeometrySpec,
    shape: tuple[int, ...],
    slab: tuple[int, int] | None,
    data: np.ndarray,
) -> tuple[np.ndarray, Geometry]:
    """The data the centre is estimated on, and their geometry.

    3D: the central ``CENTER_PROBE_ROWS`` detector rows of the *whole* detector, read from the
    file when the slab lacks them, so that every slab of a job (and the full job) finds the same
    axis; parallel3d rows are summed into one parallel2d sinogram. Spectral data: the first bin.
    """
    geo = spec.to_geometry(0.0)
    if geo.ndim == 2:
        return (data[0] if data.ndim == 3 else data), geo
    n_rows = shape[-2]
    c0 = max(0, n_rows // 2 - CENTER_PROBE_ROWS // 2)
    c1 = min(n_rows, c0 + CENTER_PROBE_ROWS)
    lo, hi = slab or (0, n_rows)
    if lo <= c0 and c1 <= hi:
        probe = data[..., c0 - lo : c1 - lo, :]
    else:
        raw = _read_frames(src, (c0, c1))
        white, dark = _read_field(src, "white", (c0, c1)), _read_field(src, "dark", (c0, c1))
        probe = (
            raw.astype(np.float32)
            if white is None or dark is None
            else _flat_dark_log(raw, white, dark)
        )
    if probe.ndim == 4:
        probe = probe[0]
    if isinstance(geo, Parallel3D):
        return probe.sum(axis=1), geo.slice_geometry()
    assert isinstance(geo, Cone3D)
    return probe, replace(geo, det_rows=c1 - c0)


def _slab_geometry(geometry: Geometry, rows: tuple[int, int]) -> Geometry:
    """A parallel3d geometry cut to detector rows [r0, r1) and the matching volume slices."""
    if not isinstance(geometry, Parallel3D):
        raise DatasetError(f"a rows slab needs a parallel3d geometry, not {geometry.type}")
    r0, r1 = rows
    vol = geometry.volume
    if not geometry.one_slice_per_row:
        raise DatasetError(
            "a rows slab needs one volume slice per detector row (volume z == detector rows)"
        )
    slab_vol = VolumeGrid(shape=(r1 - r0, *vol.shape[1:]), voxel_size=vol.voxel_size)
    return replace(geometry, det_rows=r1 - r0, volume=slab_vol)


def _likely_mistakes(
    src: _Source, dtype: np.dtype, preprocessed: bool, geometry_source: str
) -> list[str]:
    """Input that follows the contract but is probably not what the user meant: said, not
    refused (theta in radians without a units attribute; raw counts without flats and darks)."""
    notes = []
    angles = src.angles_deg
    if (
        angles is not None
        and not src.angle_units_given
        and geometry_source == "default"
        and angles.size >= 8
        and 0 < float(np.ptp(angles)) <= 2 * np.pi * 1.01
    ):
        notes.append(
            f"{src.angle_name} spans only {float(np.ptp(angles)):.3g} degrees and has no units "
            "attribute: if the angles are radians, set its units attribute to 'rad'"
        )
    if not preprocessed and np.dtype(dtype).kind in "iu":
        notes.append(
            f"{src.data_name} holds integers but no flats and darks were given, so it is taken "
            "as line integrals; raw counts need flats and darks (Data Exchange data_white and "
            "data_dark, NXtomo image_key 1 and 2)"
        )
    return [*src.notes, *notes]


def _validate_rows(rows: tuple[int, int] | None, n_rows: int) -> tuple[int, int] | None:
    if rows is None:
        return None
    r0, r1 = (int(rows[0]), int(rows[1]))
    if not 0 <= r0 < r1 <= n_rows:
        raise DatasetError(f"rows slab {rows} lies outside the detector's 0..{n_rows}")
    return (r0, r1)


def load_dataset(
    path: PathLike,
    geometry: dict[str, Any] | str | GeometrySpec | None = None,
    rows: tuple[int, int] | None = None,
    nxtomo_paths: dict[str, str] | None = None,
    max_bytes: int | None = None,
    center_offset: float | None = None,
) -> Dataset:
    """Read ``path`` (format detected) into float32 line integrals and a geometry.

    ``geometry`` overrides the file's; ``rows`` = (start, stop) reads a slab of detector rows of a
    parallel3d dataset; ``nxtomo_paths`` overrides where NXtomo keeps ``data``,
    ``rotation_angle`` and ``image_key`` (relative to the entry, or absolute); ``max_bytes``
    bounds the bytes read (default ``TOMOSEG_MAX_DATASET_BYTES`` or 8 GiB); ``center_offset``
    replaces an ``"auto"`` estimate (e.g. a value already estimated on the full dataset).
    """
    p = Path(path)
    src = _open_source(p, nxtomo_paths)
    try:
        return _load(src, p, geometry, rows, max_bytes, center_offset)
    except (OSError, KeyError, RuntimeError) as exc:
        raise DatasetError(f"{p.name} is a truncated or corrupt HDF5 file ({exc})") from None
    finally:
        if src.file is not None:
            src.file.close()


def _load(
    src: _Source,
    path: Path,
    geometry: dict[str, Any] | str | GeometrySpec | None,
    rows: tuple[int, int] | None,
    max_bytes: int | None,
    center_offset: float | None,
) -> Dataset:
    _check_dtype(np.dtype(src.data.dtype), src.data_name)
    src, shape, spec, source_of_geometry = _shape_and_spec(src, geometry)
    spectral = len(shape) == 4
    if spectral and src.energies_kev is not None and len(src.energies_kev) != shape[0]:
        raise DatasetError(
            f"/exchange/energy_kev has {len(src.energies_kev)} bins but the data have {shape[0]}"
        )
    slab = _validate_rows(rows, shape[-2])
    if slab is not None and spec.type != "parallel3d":
        raise DatasetError(f"a rows slab needs a parallel3d geometry, not {spec.type}")
    read_rows = slab or (0, shape[-2])
    nbytes = int(np.prod(shape[:-2])) * (read_rows[1] - read_rows[0]) * shape[-1]
    nbytes *= max(4, np.dtype(src.data.dtype).itemsize)
    bound = max_dataset_bytes() if max_bytes is None else int(max_bytes)
    if nbytes > bound:
        raise DatasetError(
            f"{src.data_name} is too large: {_format_bytes(nbytes)} to read, the bound is "
            f"{_format_bytes(bound)} (read a rows slab or raise {MAX_BYTES_ENV})"
        )
    raw = _read_frames(src, slab)
    white, dark = _read_field(src, "white", slab), _read_field(src, "dark", slab)
    if white is not None and dark is not None:
        if white.shape != raw.shape[:-3] + raw.shape[-2:] or dark.shape != white.shape:
            raise DatasetError(
                f"flat/dark fields of shape {white.shape}/{dark.shape} do not match frames "
                f"{raw.shape[-2:]}"
            )
        _check_finite(raw, src.data_name)  # before -log, which would clip a NaN to a finite value
        data = _flat_dark_log(raw, white, dark)
        data, pixel_notes = _repair_bad_pixels(data, raw, white, dark)
        preprocessed = True
    else:
        # A .npy memmap is read-only: copy it, so the arrays handed on are ordinary and writable.
        data = raw.astype(np.float32, copy=not raw.flags.writeable)
        preprocessed = False
        pixel_notes = _transmission_note(data, src.data_name)
    warnings = [*_likely_mistakes(src, raw.dtype, preprocessed, source_of_geometry), *pixel_notes]
    _check_finite(data, src.data_name)
    # faint data are judged on the whole scan only: a few faint projections (or rows, in a slab)
    # beside normal ones are fine, and inspection samples only three projections
    _check_magnitude(max_abs(data), src.data_name, lower=slab is None)
    if spec.type in ("parallel2d", "fan2d"):
        data = data[..., 0, :]  # (…, angles, 1, det) -> (…, angles, det)
    offset_used: float | None = None
    center_method = "given"
    centre_notes: list[str] = []
    if spec.needs_center_estimate:
        if center_offset is not None:
            offset_used = float(center_offset)
        else:
            probe, probe_geo = _center_probe(src, spec, shape, slab, data)
            offset_used, center_method, searched = _estimate_center_offset(probe, probe_geo)
            centre_notes = _centre_warnings(offset_used, center_method, searched, probe)
    geo = spec.to_geometry(center_offset=offset_used)
    full_json = geometry_to_json(geo)
    if slab is not None:
        geo = _slab_geometry(geo, slab)
    return Dataset(
        data=np.ascontiguousarray(data, dtype=np.float32),
        geometry=geo,
        geometry_json=geometry_to_json(geo),
        kind="spectral" if spectral else "projections",
        energies_kev=src.energies_kev,
        meta={
            "format": src.format,
            "path": str(path),
            "geometry_source": source_of_geometry,
            "rows": list(slab) if slab else None,
            "center_offset_used": geo.center_offset,
            "center_offset_estimated": offset_used is not None and center_offset is None,
            "center_offset_method": center_method,
            "preprocessed": preprocessed,
            "warnings": [*warnings, *centre_notes],
            "full_shape": list(shape),
            "full_geometry_json": full_json,
        },
    )


def inspect_dataset(
    path: PathLike,
    geometry: dict[str, Any] | str | GeometrySpec | None = None,
    nxtomo_paths: dict[str, str] | None = None,
    max_bytes: int | None = None,
) -> dict[str, Any]:
    """Cheap validation without reading the data: ``{format, shape, dtype, geometry, kind, raw,
    warnings}`` (``warnings`` as ``load_dataset``'s ``meta["warnings"]``).

    Checks the format, the datasets, dtype, shape against the geometry, the angle list, the size
    bound, NaN/Inf in the first, middle and last projection, and NaN/Inf or an empty stack in the
    flats and darks (whole up to ``INSPECT_FIELD_BYTES``); the full check happens at load.
    ``geometry`` is the JSON that will be used (``"auto"`` left unresolved).
    """
    p = Path(path)
    src = _open_source(p, nxtomo_paths)
    try:
        _check_dtype(np.dtype(src.data.dtype), src.data_name)
        src, shape, spec, source_of_geometry = _shape_and_spec(src, geometry)
        nbytes = int(np.prod(shape)) * max(4, np.dtype(src.data.dtype).itemsize)
        bound = max_dataset_bytes() if max_bytes is None else int(max_bytes)
        if nbytes > bound:
            raise DatasetError(
                f"{src.data_name} is too large: {_format_bytes(nbytes)}, "
                f"the bound is {_format_bytes(bound)}"
            )
        n = shape[-3]
        for k in sorted({0, n // 2, n - 1}):
            frame_no = int(src.frame_index[k]) if src.frame_index is not None else k
            frames = (
                [src.data[b, frame_no] for b in range(shape[0])] if len(shape) == 4 else [src.data]
            )
            picked = None if len(shape) == 4 else np.array([frame_no])
            if any(first_non_finite(f, picked) is not None for f in frames):
                raise DatasetError(f"{src.data_name} contains NaN or Inf values (projection {k})")
            if src.white is None:  # raw counts are turned into line integrals at load
                peak = max(max_abs(f, picked) for f in frames)
                _check_magnitude(peak, f"{src.data_name} (projection {k})", lower=False)
        _inspect_fields(src)
        out_shape = list(shape)
        if spec.type in ("parallel2d", "fan2d"):
            out_shape = [*shape[:-2], shape[-1]]
        return {
            "format": src.format,
            "shape": out_shape,
            "dtype": str(np.dtype(src.data.dtype)),
            "geometry": spec.model_dump(mode="json", exclude_none=True),
            "geometry_source": source_of_geometry,
            "kind": "spectral" if len(shape) == 4 else "projections",
            "raw": src.white is not None,
            "warnings": _likely_mistakes(
                src, np.dtype(src.data.dtype), src.white is not None, source_of_geometry
            ),
        }
    except (OSError, KeyError, RuntimeError) as exc:
        raise DatasetError(f"{p.name} is a truncated or corrupt HDF5 file ({exc})") from None
    finally:
        if src.file is not None:
            src.file.close()
