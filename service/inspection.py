"""Dataset validation at upload/registration (torch-free): format, shape, dtype, finiteness, geometry.

Cheap checks of its own first (magic bytes, dimension limits, a full NaN/Inf scan), then the
torch-free ``algorithms.io.datasets.inspect_dataset`` for formats and geometry agreement.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
NPY_SIGNATURE = b"\x93NUMPY"


class InvalidDataset(ValueError):
    """The file is not a usable dataset; ``status`` is the HTTP status the API answers with."""

    def __init__(self, message: str, status: int = 422) -> None:
        super().__init__(message)
        self.status = status


def sniff_format(path: Path) -> str:
    """``hdf5`` or ``npy`` from the file's magic bytes (HDF5 may sit behind a user block)."""
    with open(path, "rb") as fh:
        head = fh.read(8)
        if head.startswith(NPY_SIGNATURE[:6]):
            return "npy"
        offset = 512
        while head != HDF5_SIGNATURE:
            fh.seek(offset)
            head = fh.read(8)
            if len(head) < 8 or offset > 1 << 20:
                break
            offset *= 2
    if head == HDF5_SIGNATURE:
        return "hdf5"
    raise InvalidDataset("not an HDF5 (Data Exchange / NXtomo) or .npy file", status=415)


def _check_dims(shape: tuple[int, ...], max_elements: int, max_dimension: int) -> None:
    elements = 1
    for n in shape:
        elements *= int(n)
    if any(n > max_dimension for n in shape) or elements > max_elements:
        raise InvalidDataset(
            f"data shape {list(shape)} exceeds the limits (each axis <= {max_dimension}, "
            f"<= {max_elements} elements)"
        )
    if elements == 0:
        raise InvalidDataset(f"data shape {list(shape)} is empty")


def _check_finite(data: Any, frames: Any = None, name: str = "data") -> None:
    """Every value finite (float data), every chunk readable (any data: a corrupt chunk or a
    failed checksum shows here, not in a job), read in bounded blocks of whole projections or
    rows of one; only the ``frames`` a reader uses when given (NXtomo: not invalid frames)."""
    import numpy as np

    from algorithms.io.blocks import first_non_finite, read_all

    if data.ndim == 0:
        raise InvalidDataset("data is a scalar, expected (angles, rows, cols)")
    if data.shape[0] == 0:
        return
    index = None if frames is None else np.asarray(frames, dtype=np.int64)
    if index is not None and index.size == 0:
        return
    if np.dtype(data.dtype).kind != "f":
        read_all(data, index)
        return
    where = first_non_finite(data, index)
    if where is not None:
        raise InvalidDataset(f"{name} contains NaN or Inf (first at index {where})")


def check_references(path: Path, roots: list[Path] | None) -> None:
    """HDF5 external links, virtual datasets and external storage name other files: refused in
    uploads (``roots`` None: a client must not make the server read its files), and allowed in
    registrations only when every target lies under an allowed root (403 otherwise)."""
    from algorithms.io.h5refs import VirtualCycle, unsafe_references

    try:
        unsafe = unsafe_references(path, roots or [])
    except VirtualCycle as exc:
        raise InvalidDataset(str(exc)) from exc
    except (OSError, KeyError, RuntimeError) as exc:
        raise InvalidDataset(f"unreadable or truncated HDF5 file: {exc}") from exc
    if not unsafe:
        return
    ref = unsafe[0].reference
    if roots is None:
        raise InvalidDataset(
            f"{ref.where} is an HDF5 {ref.kind} to another file ({ref.target.name}); an upload "
            "must hold its own data (register the files from a shared path instead)"
        )
    raise InvalidDataset(f"{ref.where} is an HDF5 {ref.kind} {unsafe[0].reason}", status=403)


def check_side_file(side: Path, roots: list[Path]) -> None:
    """A registered ``.npy``'s geometry JSON follows the registration rule: inside the roots,
    links resolved (403 otherwise)."""
    try:
        real = side.resolve(strict=True)
    except (OSError, RuntimeError):
        raise InvalidDataset(f"{side.name} (the geometry beside the .npy) cannot be read") from None
    if not any(real.is_relative_to(Path(root).resolve()) for root in roots):
        raise InvalidDataset(
            f"{side.name} (the geometry beside the .npy) is outside the allowed roots", status=403
        )


def inspect_file(
    path: Path,
    geometry: dict[str, Any] | None = None,
    *,
    max_elements: int = 2 * 1024**3,
    max_dimension: int = 65_536,
    reference_roots: list[Path] | None = None,
) -> dict[str, Any]:
    """Validate ``path`` and describe it: ``format``, ``shape``, ``dtype``, ``geometry``, ``kind``.

    The service's own checks run first (magic bytes, dimension limits, every value finite: the
    reader only samples three projections), then the data team's ``inspect_dataset`` (formats,
    NXtomo keys, geometry against the shape). HDF5 references to other files are checked
    before anything is read (``check_references``: ``reference_roots`` None for uploads, the
    allowed roots for registrations). Raises InvalidDataset (422, 403, or 415 for a file that is
    neither HDF5 nor .npy).
    """
    from algorithms.io.datasets import geometry_side_file

    fmt = sniff_format(path)
    if fmt == "hdf5":
        check_references(path, reference_roots)
    side = geometry_side_file(path) if fmt == "npy" else None
    if side is not None and reference_roots is not None:
        check_side_file(side, reference_roots)
    if fmt == "npy" and geometry is None and side is None:
        # an upload has no side file (a registered file may): the geometry comes with the request
        raise InvalidDataset(
            "a .npy upload needs its geometry: the multipart field 'geometry', the X-Geometry "
            "header, tus metadata 'geometry' or the registration's 'geometry'"
        )
    _precheck(path, fmt, max_elements, max_dimension)
    from pydantic import ValidationError

    from algorithms.io.datasets import DatasetError, inspect_dataset

    try:
        info = inspect_dataset(path, geometry, max_bytes=max_elements * 8)
    except DatasetError as exc:
        raise InvalidDataset(str(exc)) from exc
    except ValidationError as exc:  # a geometry the schema rejects
        raise InvalidDataset(f"invalid geometry: {exc}") from exc
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:
        raise InvalidDataset(f"unusable file: {exc}") from exc
    except MemoryError:
        raise InvalidDataset("the file declares more data than the server can read") from None
    check_volume_size(info["geometry"], max_elements)
    return {
        "format": info["format"],
        "shape": list(info["shape"]),
        "dtype": info["dtype"],
        "geometry": info["geometry"],
        "kind": info.get("kind", "projections"),
        "warnings": list(info.get("warnings", [])),
    }


def check_volume_size(geometry: dict[str, Any], max_elements: int) -> None:
    """An explicit reconstruction grid is bounded like the data (``max_array_elements``); the
    default grid follows the detector, which the data's own bound already limits."""
    shape = (geometry.get("volume") or {}).get("shape") or []
    elements = 1
    for n in shape:
        elements *= int(n)
    if elements > max_elements:
        raise InvalidDataset(
            f"volume.shape {list(shape)} has {elements} voxels; at most {max_elements}"
        )


def check_geometry(
    path: Path, geometry: dict[str, Any], fmt: str, shape: list[int]
) -> dict[str, Any]:
    """A job's geometry override, checked against the stored dataset (no full rescan)."""
    from algorithms.io.datasets import DatasetError, inspect_dataset

    try:
        return inspect_dataset(path, geometry)["geometry"]
    except DatasetError as exc:
        raise InvalidDataset(str(exc)) from exc
    except ValueError as exc:
        raise InvalidDataset(f"invalid geometry: {exc}") from exc


def _precheck(path: Path, fmt: str, max_elements: int, max_dimension: int) -> None:
    """Dimension limits before anything is read, then a full finiteness scan in blocks."""
    import numpy as np

    if fmt == "npy":
        try:
            data = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OverflowError, OSError) as exc:
            raise InvalidDataset(f"unreadable .npy file: {exc}") from exc
        _check_dims(data.shape, max_elements, max_dimension)
        _check_finite(data)
        return
    import h5py

    try:
        fh = h5py.File(path, "r")
    except OSError as exc:
        raise InvalidDataset(f"unreadable or truncated HDF5 file: {exc}") from exc
    from algorithms.io.datasets import DatasetError, frames_read, projection_dataset

    with fh:
        try:
            dset = projection_dataset(fh)
            if dset.shape is None:
                raise InvalidDataset(f"{dset.name} has an empty (null) dataspace")
            _check_dims(dset.shape, max_elements, max_dimension)
            if dset.dtype.kind not in "fiu":
                raise InvalidDataset(f"dtype {dset.dtype} is not numeric")
            for field in ("exchange/data_white", "exchange/data_dark"):
                ref = fh.get(field)
                if isinstance(ref, h5py.Dataset) and ref.shape is not None:
                    _check_dims(ref.shape, max_elements, max_dimension)
            _check_finite(dset, frames_read(fh), name=dset.name)
        except DatasetError as exc:
            raise InvalidDataset(str(exc)) from exc
        except (OSError, KeyError, RuntimeError) as exc:
            raise InvalidDataset(f"unreadable or truncated HDF5 file: {exc}") from exc
