"""Datasets: streaming upload, registration of shared files, list, get, delete."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from pydantic import ValidationError

from service.auth import Reader, Submitter
from service.datasets_service import (
    dataset_public,
    discard,
    finalize_dataset,
    new_dataset_dir,
    parse_geometry_field,
    resolve_registration,
)
from service.deps import StorageDep, StoreDep
from service.errors import Problem, remove_or_503, validation_errors
from service.pagination import PageSize, PageToken, check_page_size, invalid_page_token
from service.schemas import DatasetList, DatasetPublic, DatasetRegister
from service.settings import SettingsDep
from service.uploads import (
    MAX_FORM_FIELD,
    check_declared_length,
    receive_multipart,
    receive_raw,
    stored_name,
)
from workers.store import PageTokenError

router = APIRouter(prefix="/v1/datasets", tags=["datasets"])
RAW_TYPES = {"application/octet-stream", "application/x-hdf5", "application/x-npy"}

UPLOAD_DOC = {
    "requestBody": {
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {"type": "string", "format": "binary"},
                        "geometry": {"type": "string", "description": "geometry JSON"},
                    },
                }
            },
            "application/json": {"schema": DatasetRegister.model_json_schema()},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
        "required": True,
    }
}


@router.post("", status_code=201, response_model=DatasetPublic, openapi_extra=UPLOAD_DOC)
async def create_dataset(
    request: Request,
    principal: Submitter,
    settings: SettingsDep,
    store: StoreDep,
    storage: StorageDep,
) -> DatasetPublic:
    """Upload (multipart field ``file`` + optional ``geometry``; or a raw body) or register a shared file."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type == "application/json":
        try:
            body = DatasetRegister.model_validate_json(await request.body())
        except ValidationError as exc:
            if any(err.get("type") == "json_invalid" for err in exc.errors()):
                raise Problem(400, "the request body is not valid JSON") from exc
            errors = validation_errors(list(exc.errors()))
            raise Problem(
                422, "; ".join(f"{e['field']}: {e['message']}" for e in errors), errors=errors
            ) from exc
        geometry = parse_geometry_field(body.geometry)
        real = resolve_registration(body.path, settings.allowed_roots, settings.data_dir)
        dataset_id, folder = new_dataset_dir(storage)
        folder.rmdir()  # registered files are not ours: no folder
        row = await finalize_dataset(
            store=store,
            storage=storage,
            settings=settings,
            dataset_id=dataset_id,
            path=real,
            filename=real.name,
            geometry=geometry,
            owner=principal.name,
            sha256=None,
            size=real.stat().st_size,
            registered=True,
        )
        return dataset_public(row)
    if content_type != "multipart/form-data" and content_type not in RAW_TYPES:
        raise Problem(
            415,
            f"unsupported content type {content_type or 'none'!r}: use multipart/form-data, "
            "application/octet-stream or application/json (registration)",
        )
    check_declared_length(request, settings.max_upload_bytes)
    dataset_id, folder = new_dataset_dir(storage)
    try:
        if content_type == "multipart/form-data":
            part = folder / ".upload.part"
            got = await receive_multipart(request, part, settings.max_upload_bytes)
            geometry = parse_geometry_field(got.fields.get("geometry"))
        else:
            part = folder / ".upload.part"
            got = await receive_raw(request, part, settings.max_upload_bytes)
            got.filename = request.headers.get("x-filename", "data.h5")
            header = request.headers.get("x-geometry")
            if header is not None and len(header) > MAX_FORM_FIELD:  # as the multipart field
                raise Problem(413, f"X-Geometry is larger than {MAX_FORM_FIELD} bytes")
            geometry = parse_geometry_field(header)
        if got.size == 0:
            raise Problem(
                422, "the uploaded file is empty", errors=[{"field": "file", "message": "empty"}]
            )
        final = folder / stored_name(got.filename, part)
        part.replace(final)
    except BaseException:
        discard(storage, dataset_id)
        raise
    row = await finalize_dataset(
        store=store,
        storage=storage,
        settings=settings,
        dataset_id=dataset_id,
        path=final,
        filename=final.name,
        geometry=geometry,
        owner=principal.name,
        sha256=got.sha256,
        size=got.size,
    )
    return dataset_public(row)


@router.get("", response_model=DatasetList)
def list_datasets(
    principal: Reader,
    settings: SettingsDep,
    store: StoreDep,
    page_size: PageSize = None,
    page_token: PageToken = None,
) -> DatasetList:
    size = check_page_size(settings, page_size)
    owner = None if principal.is_admin else principal.name
    try:
        rows, token = store.list_datasets(owner, page_size=size, page_token=page_token)
    except PageTokenError as exc:
        raise invalid_page_token(exc) from exc
    return DatasetList(items=[dataset_public(r) for r in rows], next_page_token=token)


def _owned(store: StoreDep, dataset_id: str, principal: Reader) -> object:
    row = store.get_dataset(dataset_id)
    if row is None or (not principal.is_admin and row.owner != principal.name):
        raise Problem(404, f"no dataset {dataset_id!r}")
    return row


@router.get("/{dataset_id}", response_model=DatasetPublic)
def get_dataset(dataset_id: str, principal: Reader, store: StoreDep) -> DatasetPublic:
    return dataset_public(_owned(store, dataset_id, principal))  # type: ignore[arg-type]


@router.delete("/{dataset_id}", status_code=204)
def delete_dataset(
    dataset_id: str, principal: Submitter, store: StoreDep, storage: StorageDep
) -> Response:
    row = _owned(store, dataset_id, principal)
    active = store.mark_deleting(dataset_id)  # from here on no job can be submitted on it
    if active:
        raise Problem(
            409,
            f"dataset {dataset_id} is used by {active} queued or running job(s); cancel them first",
        )
    if not row.registered:  # type: ignore[attr-defined]
        try:
            remove_or_503(lambda: storage.remove_dataset(dataset_id, strict=True), dataset_id)
        except Problem:
            store.mark_deleting(dataset_id, deleting=False)  # kept, and usable again
            raise
    store.delete_dataset(dataset_id)  # only once its files are gone: a record is never orphaned
    return Response(status_code=204)
