"""Turning a received or registered file into a validated dataset record (nothing stored on error)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from fastapi.concurrency import run_in_threadpool

from service.errors import Problem
from service.inspection import InvalidDataset, inspect_file
from service.schemas import DatasetPublic
from workers.settings import Settings
from workers.storage import Storage, file_identity, sha256_file
from workers.store import DatasetRow, Store, as_utc, new_id


def parse_geometry_field(raw: str | dict[str, Any] | None) -> dict[str, Any] | None:
    """The optional geometry (form field text or JSON object), validated against the contract."""
    if raw is None or raw == "":
        return None
    if isinstance(raw, str):
        try:
            raw = json.loads(raw)
        except RecursionError:
            raise Problem(
                422,
                "geometry is nested too deeply to be a geometry",
                errors=[{"field": "geometry", "message": "nested too deeply"}],
            ) from None
        except json.JSONDecodeError as exc:
            raise Problem(
                422,
                f"geometry is not JSON: {exc}",
                errors=[{"field": "geometry", "message": str(exc)}],
            ) from exc
    if not isinstance(raw, dict):
        raise Problem(
            422,
            "geometry must be a JSON object",
            errors=[{"field": "geometry", "message": "not an object"}],
        )
    from pydantic import ValidationError

    from algorithms.geometry_schema import parse_geometry

    try:
        parse_geometry(raw)
    except ValidationError as exc:
        from service.errors import validation_errors

        errors = validation_errors(list(exc.errors()), prefix="geometry.")
        raise Problem(
            422,
            "invalid geometry: " + "; ".join(f"{e['field']}: {e['message']}" for e in errors[:5]),
            errors=errors,
        ) from exc
    return raw


def dataset_public(row: DatasetRow) -> DatasetPublic:
    return DatasetPublic(
        id=row.id,
        filename=row.filename,
        format=row.format,
        shape=list(row.shape.get("shape", [])),
        dtype=row.dtype,
        size=row.size,
        sha256=row.sha256,
        geometry=row.geometry,
        registered=row.registered,
        created=as_utc(row.created) or row.created,
        warnings=list(row.shape.get("warnings", [])),
    )


async def finalize_dataset(
    *,
    store: Store,
    storage: Storage,
    settings: Settings,
    dataset_id: str,
    path: Path,
    filename: str,
    geometry: dict[str, Any] | None,
    owner: str,
    sha256: str | None,
    size: int,
    registered: bool = False,
) -> DatasetRow:
    """Validate ``path`` and record it; on any error remove what was stored and raise a Problem."""
    try:
        info = await run_in_threadpool(
            inspect_file,
            path,
            geometry,
            max_elements=settings.max_array_elements,
            max_dimension=settings.max_dimension,
            reference_roots=list(settings.allowed_roots) if registered else None,
        )
        if sha256 is None:
            sha256 = await run_in_threadpool(sha256_file, path)
    except InvalidDataset as exc:
        if not registered:
            storage.remove_dataset(dataset_id)
        raise Problem(exc.status, str(exc)) from exc
    except BaseException:
        if not registered:
            storage.remove_dataset(dataset_id)
        raise
    row = DatasetRow(
        id=dataset_id,
        owner=owner,
        filename=filename,
        path=str(path),
        registered=registered,
        format=info["format"],
        # The JSON column holds what inspection found beside the shape (no schema migration).
        shape={
            "shape": info["shape"],
            "kind": info.get("kind", "projections"),
            "warnings": info.get("warnings", []),
            "file": file_identity(path),
        },
        dtype=info["dtype"],
        size=size,
        sha256=sha256,
        geometry=info["geometry"],
    )
    try:
        return store.add_dataset(row)
    except BaseException:  # no record (a full disk, a lost database): no file either
        if not registered:
            storage.remove_dataset(dataset_id)
        raise


def new_dataset_dir(storage: Storage) -> tuple[str, Path]:
    dataset_id = new_id("ds")
    folder = storage.dataset_dir(dataset_id)
    folder.mkdir(parents=True, exist_ok=False)
    return dataset_id, folder


def discard(storage: Storage, dataset_id: str) -> None:
    shutil.rmtree(storage.dataset_dir(dataset_id), ignore_errors=True)


def resolve_registration(path_text: str, roots: list[Path], data_dir: Path | None = None) -> Path:
    """The real file a registration names, only inside an allowed root (symlinks resolved first)
    and never inside the service's own ``data_dir`` (other owners' uploads and artifacts live
    there, whatever root contains it)."""
    if not roots:
        raise Problem(403, "registration of shared files is disabled (set TOMOSEG_ALLOWED_ROOTS)")
    if "\x00" in path_text:
        raise Problem(
            422, "path contains a NUL byte", errors=[{"field": "path", "message": "NUL byte"}]
        )
    candidate = Path(path_text)
    if not candidate.is_absolute():
        raise Problem(
            422, "path must be absolute", errors=[{"field": "path", "message": "not absolute"}]
        )
    root_reals = [Path(root).resolve() for root in roots]
    # The roots are checked before existence, so that a path outside them answers 403 whether or
    # not it exists (no probing of the server's file system).
    if not any(candidate.resolve().is_relative_to(r) for r in root_reals):
        raise Problem(403, f"{path_text} is outside the allowed roots")
    if data_dir is not None and candidate.resolve().is_relative_to(Path(data_dir).resolve()):
        raise Problem(403, f"{path_text} is inside the service's data folder, which is not shared")
    try:
        real = candidate.resolve(strict=True)
    except (OSError, RuntimeError):
        raise Problem(404, f"no such file: {path_text}") from None
    for root_real in root_reals:
        if real.is_relative_to(root_real):
            if not real.is_file():
                raise Problem(
                    422,
                    f"{path_text} is not a regular file",
                    errors=[{"field": "path", "message": "not a file"}],
                )
            return real
    raise Problem(403, f"{path_text} is outside the allowed roots")
