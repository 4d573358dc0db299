"""Resumable uploads: the tus 1.0 core protocol with the creation and termination extensions.

A finished upload becomes a dataset (validated like any upload); its id is returned in the
``Tomoseg-Dataset-Id`` header of the last PATCH and by ``GET /v1/uploads/{id}``.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request, Response
from starlette.requests import ClientDisconnect

from service.auth import Principal, Submitter
from service.datasets_service import finalize_dataset, new_dataset_dir, parse_geometry_field
from service.deps import StorageDep, StoreDep
from service.errors import TUS_RESUMABLE, Problem, remove_or_503
from service.settings import SettingsDep
from service.uploads import body_chunks, stored_name
from workers.storage import Storage
from workers.store import new_id

router = APIRouter(prefix="/v1/uploads", tags=["uploads"])
TUS_VERSION = TUS_RESUMABLE  # service.errors adds it to error answers too


def _tus_headers(settings: Any) -> dict[str, str]:
    return {
        "Tus-Resumable": TUS_VERSION,
        "Tus-Version": TUS_VERSION,
        "Tus-Extension": "creation,termination",
        "Tus-Max-Size": str(settings.max_upload_bytes),
    }


def _require_tus(request: Request) -> None:
    if request.headers.get("tus-resumable") != TUS_VERSION:
        raise Problem(
            412, f"Tus-Resumable: {TUS_VERSION} is required", headers={"Tus-Version": TUS_VERSION}
        )


def _meta_path(storage: Storage, upload_id: str) -> Path:
    return storage.upload_path(upload_id).with_suffix(".json")


def _load(storage: Storage, upload_id: str, principal: Principal) -> dict[str, Any]:
    """The upload's metadata, for its owner or an admin (404 for anyone else, as for no upload)."""
    if not upload_id.startswith("up_") or "/" in upload_id:
        raise Problem(404, f"no upload {upload_id!r}")
    try:
        meta = json.loads(_meta_path(storage, upload_id).read_text())
    except (OSError, ValueError):
        raise Problem(404, f"no upload {upload_id!r}") from None
    if meta["owner"] != principal.name and not principal.is_admin:
        raise Problem(404, f"no upload {upload_id!r}")
    return meta


def _save(storage: Storage, upload_id: str, meta: dict[str, Any]) -> None:
    path = _meta_path(storage, upload_id)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta))
    os.replace(tmp, path)


@contextmanager
def _exclusive(storage: Storage, upload_id: str) -> Iterator[None]:
    """One writer per upload (across threads and processes): a second PATCH or DELETE while one
    runs would interleave its bytes with the first's (a client retry racing its original) and
    could destroy the upload; it is 423 Locked instead, as tusd answers, and can be retried."""
    lock_path = storage.upload_path(upload_id).with_suffix(".lock")
    fd = os.open(lock_path, os.O_CREAT | os.O_RDWR, 0o600)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise Problem(
                423,
                "another request is writing this upload; retry once it has finished (HEAD gives "
                "the offset)",
            ) from None
        yield
    finally:
        os.close(fd)


def _parse_metadata(header: str) -> dict[str, str]:
    out = {}
    for item in filter(None, (p.strip() for p in header.split(","))):
        key, _, value = item.partition(" ")
        try:
            raw = base64.b64decode(value, validate=True) if value else b""
        except ValueError:
            raise Problem(400, f"Upload-Metadata value of {key!r} is not base64") from None
        try:
            out[key] = raw.decode()
        except UnicodeDecodeError:
            raise Problem(
                400, f"Upload-Metadata value of {key!r} is base64 but not UTF-8 text"
            ) from None
    return out


@router.options("", status_code=204)
def tus_options(settings: SettingsDep) -> Response:
    return Response(status_code=204, headers=_tus_headers(settings))


@router.post("", status_code=201)
def tus_create(
    request: Request, principal: Submitter, settings: SettingsDep, storage: StorageDep
) -> Response:
    """Create an upload of ``Upload-Length`` bytes (metadata: ``filename``, ``geometry``)."""
    _require_tus(request)
    length_text = request.headers.get("upload-length", "")
    if not length_text.isdigit():
        raise Problem(400, "Upload-Length (a byte count) is required")
    length = int(length_text)
    if length == 0:  # as for the other upload routes: nothing to store is bad data
        raise Problem(
            422, "the uploaded file is empty", errors=[{"field": "Upload-Length", "message": "0"}]
        )
    if length > settings.max_upload_bytes:
        raise Problem(
            413, f"upload of {length} bytes exceeds the limit of {settings.max_upload_bytes} bytes"
        )
    metadata = _parse_metadata(request.headers.get("upload-metadata", ""))
    parse_geometry_field(metadata.get("geometry"))  # fail now, not after gigabytes
    upload_id = new_id("up")
    storage.upload_path(upload_id).touch()
    _save(
        storage,
        upload_id,
        {"owner": principal.name, "length": length, "metadata": metadata, "dataset_id": None},
    )
    headers = dict(_tus_headers(settings), Location=f"/v1/uploads/{upload_id}")
    return Response(status_code=201, headers=headers)


@router.head("/{upload_id}")
def tus_head(
    upload_id: str, principal: Submitter, settings: SettingsDep, storage: StorageDep
) -> Response:
    meta = _load(storage, upload_id, principal)
    offset = meta["length"] if meta["dataset_id"] else storage.upload_path(upload_id).stat().st_size
    headers = {
        "Tus-Resumable": TUS_VERSION,
        "Upload-Offset": str(offset),
        "Upload-Length": str(meta["length"]),
        "Cache-Control": "no-store",
    }
    return Response(status_code=200, headers=headers)


@router.get("/{upload_id}")
def upload_status(upload_id: str, principal: Submitter, storage: StorageDep) -> dict[str, Any]:
    """Not part of tus: the offset, length and (once complete) the dataset id."""
    meta = _load(storage, upload_id, principal)
    path = storage.upload_path(upload_id)
    offset = meta["length"] if meta["dataset_id"] else path.stat().st_size
    return {
        "id": upload_id,
        "offset": offset,
        "length": meta["length"],
        "dataset_id": meta["dataset_id"],
    }


@router.patch("/{upload_id}", status_code=204)
async def tus_patch(
    upload_id: str,
    request: Request,
    principal: Submitter,
    settings: SettingsDep,
    store: StoreDep,
    storage: StorageDep,
) -> Response:
    """Append bytes at ``Upload-Offset``; bytes received before a disconnect are kept."""
    _require_tus(request)
    if request.headers.get("content-type", "") != "application/offset+octet-stream":
        raise Problem(415, "a PATCH body must be application/offset+octet-stream")
    meta = _load(storage, upload_id, principal)
    with _exclusive(storage, upload_id):
        meta = _load(storage, upload_id, principal)
        return await _append(request, upload_id, meta, principal, settings, store, storage)


async def _append(
    request: Request,
    upload_id: str,
    meta: dict[str, Any],
    principal: Any,
    settings: Any,
    store: Any,
    storage: Storage,
) -> Response:
    """The PATCH itself, under the upload's lock."""
    path = storage.upload_path(upload_id)
    offset_text = request.headers.get("upload-offset", "")
    current = path.stat().st_size
    if meta["dataset_id"]:  # the file was moved into its dataset: nothing more to append
        raise Problem(
            409,
            f"the upload is already complete (dataset {meta['dataset_id']})",
            headers={"Upload-Offset": str(meta["length"])},
        )
    if not offset_text.isdigit() or int(offset_text) != current:
        raise Problem(
            409, f"Upload-Offset must be {current}", headers={"Upload-Offset": str(current)}
        )
    length = int(meta["length"])
    try:
        with open(path, "ab") as out:
            async for chunk in body_chunks(request):
                if current + len(chunk) > length:
                    raise Problem(413, f"the body runs past Upload-Length {length}")
                out.write(chunk)
                current += len(chunk)
    except ClientDisconnect:
        return Response(
            status_code=204, headers={"Tus-Resumable": TUS_VERSION, "Upload-Offset": str(current)}
        )
    headers = {"Tus-Resumable": TUS_VERSION, "Upload-Offset": str(current)}
    if current == length:
        dataset_id, folder = new_dataset_dir(storage)
        final = folder / stored_name(meta["metadata"].get("filename", "data.h5"), path)
        os.replace(path, final)
        _meta_path(storage, upload_id).unlink(missing_ok=True)
        row = await finalize_dataset(
            store=store,
            storage=storage,
            settings=settings,
            dataset_id=dataset_id,
            path=final,
            filename=final.name,
            geometry=parse_geometry_field(meta["metadata"].get("geometry")),
            owner=meta["owner"],  # the upload's owner, also when an admin sent the last bytes
            sha256=None,
            size=length,
        )
        meta["dataset_id"] = row.id
        path.touch()  # keep HEAD answering (offset = length) for a client that retries
        _save(storage, upload_id, meta)
        headers["Tomoseg-Dataset-Id"] = row.id
    return Response(status_code=204, headers=headers)


@router.delete("/{upload_id}", status_code=204)
def tus_delete(
    upload_id: str, request: Request, principal: Submitter, storage: StorageDep
) -> Response:
    _require_tus(request)
    _load(storage, upload_id, principal)

    def remove() -> None:  # the data first: the metadata is what makes the upload exist
        storage.upload_path(upload_id).unlink(missing_ok=True)
        _meta_path(storage, upload_id).unlink(missing_ok=True)

    with _exclusive(storage, upload_id):
        remove_or_503(remove, upload_id)
    storage.upload_path(upload_id).with_suffix(".lock").unlink(missing_ok=True)
    return Response(status_code=204, headers={"Tus-Resumable": TUS_VERSION})
