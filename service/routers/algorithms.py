"""Algorithms: every one with its version and the JSON schema of its parameters."""

from __future__ import annotations

from fastapi import APIRouter

from service.auth import Reader
from service.errors import Problem
from service.schemas import AlgorithmList, AlgorithmPublic
from service.settings import SettingsDep
from workers.params.base import AlgorithmEntry
from workers.registry import entries

router = APIRouter(prefix="/v1/algorithms", tags=["algorithms"])


def _public(entry: AlgorithmEntry) -> AlgorithmPublic:
    return AlgorithmPublic(
        name=entry.name,
        version=entry.version,
        summary=entry.summary,
        input_kind=entry.input_kind,
        queue=entry.queue,
        slab_separable=entry.slab_separable,
        geometry_types=list(entry.geometry_types),
        params_schema=entry.params.model_json_schema(),
    )


@router.get("", response_model=AlgorithmList)
def list_algorithms(_: Reader, settings: SettingsDep) -> AlgorithmList:
    return AlgorithmList(items=[_public(e) for e in entries(settings.diagnostics or None).values()])


@router.get("/{name}", response_model=AlgorithmPublic)
def get_algorithm(name: str, _: Reader, settings: SettingsDep) -> AlgorithmPublic:
    entry = entries(settings.diagnostics or None).get(name)
    if entry is None:
        raise Problem(404, f"unknown algorithm {name!r}")
    return _public(entry)
