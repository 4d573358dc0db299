"""Dataset validation at upload/registration (torch-free): format, shape, dtype, finiteness, geometry.

Cheap checks of its own first (magic bytes, dimension limits, a full NaN/Inf scan), then the
torch-free ``algorithms.io.datasets.inspect_dataset`` for formats and geometry agreement.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
NPY_SIGNATURE = b"\x93NUMPY"
FINITE_CHUNK_ELEMENTS = 4 * 1024 * 1024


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
    """Every value finite, read in blocks of whole projections into one reused buffer; only the
    ``frames`` a reader uses when given (NXtomo: not the invalid or alignment frames).

    A float64 sum is NaN or Inf exactly when a value is (float32 values cannot overflow it),
    so the common case costs one pass without a boolean temporary.
    """
    import numpy as np

    if data.ndim == 0:
        raise InvalidDataset("data is a scalar, expected (angles, rows, cols)")
    if np.dtype(data.dtype).kind != "f" or data.shape[0] == 0:
        return
    index = np.arange(data.shape[0]) if frames is None else np.asarray(frames, dtype=np.int64)
    frame = max(1, int(np.prod(data.shape[1:])))
    step = max(1, FINITE_CHUNK_ELEMENTS // frame)
    for start in range(0, len(index), step):
        chunk = index[start : start + step]
        lo, hi = int(chunk[0]), int(chunk[-1]) + 1
        contiguous = hi - lo == len(chunk)
        block = np.asarray(data[lo:hi] if contiguous else data[chunk])
        if not np.isfinite(block.sum(dtype=np.float64)):
            bad = np.argwhere(~np.isfinite(block))[0]
            where = [int(chunk[int(bad[0])]), *map(int, bad[1:])]
            raise InvalidDataset(f"{name} contains NaN or Inf (first at index {where})")


def check_references(path: Path, roots: list[Path] | None) -> None:
    """HDF5 external links, virtual datasets and external storage name other files: refused in
    uploads (``roots`` None: a client must not make the server read its files), and allowed in
    registrations only when every target lies under an allowed root (403 otherwise)."""
    from algorithms.io.h5refs import references_outside

    try:
        outside = references_outside(path, roots or [])
    except (OSError, KeyError, RuntimeError) as exc:
        raise InvalidDataset(f"unreadable or truncated HDF5 file: {exc}") from exc
    if not outside:
        return
    ref = outside[0]
    if roots is None:
        raise InvalidDataset(
            f"{ref.where} is an HDF5 {ref.kind} to another file ({ref.target.name}); an upload "
            "must hold its own data (register the files from a shared path instead)"
        )
    raise InvalidDataset(
        f"{ref.where} is an HDF5 {ref.kind} to {ref.target}, outside the allowed roots",
        status=403,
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
    fmt = sniff_format(path)
    if fmt == "hdf5":
        check_references(path, reference_roots)
    sides = (path.with_suffix(".json"), path.with_name(path.stem + ".geometry.json"))
    if fmt == "npy" and geometry is None and not any(side.exists() for side in sides):
        # an upload has no side file (a registered file may): the geometry comes with the request
        raise InvalidDataset(
            "a .npy upload needs its geometry: the multipart field 'geometry', the X-Geometry "
            "header, tus metadata 'geometry' or the registration's 'geometry'"
        )
    _precheck(path, fmt, max_elements, max_dimension)
    from algorithms.io.datasets import DatasetError, inspect_dataset

    try:
        info = inspect_dataset(path, geometry, max_bytes=max_elements * 8)
    except DatasetError as exc:
        raise InvalidDataset(str(exc)) from exc
    except ValueError as exc:  # a geometry the schema rejects
        raise InvalidDataset(f"invalid geometry: {exc}") from exc
    return {
        "format": info["format"],
        "shape": list(info["shape"]),
        "dtype": info["dtype"],
        "geometry": info["geometry"],
        "kind": info.get("kind", "projections"),
        "warnings": list(info.get("warnings", [])),
    }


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
        except ValueError as exc:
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
            _check_dims(dset.shape, max_elements, max_dimension)
            if dset.dtype.kind not in "fiu":
                raise InvalidDataset(f"dtype {dset.dtype} is not numeric")
            _check_finite(dset, frames_read(fh), name=dset.name)
        except DatasetError as exc:
            raise InvalidDataset(str(exc)) from exc
        except (OSError, KeyError, RuntimeError) as exc:
            raise InvalidDataset(f"unreadable or truncated HDF5 file: {exc}") from exc
