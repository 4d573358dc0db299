"""A pydantic base model that refuses values of another JSON kind (bool, number, string) than declared."""

from __future__ import annotations

import types
import typing
from typing import Any, Literal

from pydantic import BaseModel, ValidationInfo, field_validator


class NoKindCoercion(BaseModel):
    """pydantic's lax mode reads ``true`` as 1, ``"5"`` as 5 and ``"yes"`` as true; a client
    meant none of them. Subclasses refuse them, in list items too (their own ``model_config``
    stays theirs)."""

    @field_validator("*", mode="before")
    @classmethod
    def _no_coercion_between_kinds(cls, value: Any, info: ValidationInfo) -> Any:
        if value is None or info.field_name is None:
            return value
        annotation = cls.model_fields[info.field_name].annotation
        items = list_item_annotation(annotation)
        if isinstance(value, list) and items is not None:
            for item in value:
                check_kind(item, leaf_types(items))
        elif not isinstance(value, list):  # a list member of a union cannot take a scalar
            check_kind(value, leaf_types(annotation, scalars_only=True))
            words = literal_strings(annotation)
            if isinstance(value, str) and words and value not in words:
                kinds = leaf_types(annotation, scalars_only=True) - {str, type(None)}
                if kinds and kinds <= {int, float}:  # e.g. float | Literal["auto"]: not "1.5"
                    raise ValueError(
                        f"a number or one of {sorted(words)} is expected, not {value!r}"
                    )
        return value


def check_kind(value: Any, allowed: set[Any]) -> None:
    """Refuse a value of another JSON kind than the annotation's (bool, number, string)."""
    if value is None or object in allowed:
        return
    kinds = allowed - {type(None)}
    if isinstance(value, bool) and bool not in kinds:
        raise ValueError(f"a number is expected, not {str(value).lower()}")
    if isinstance(value, str) and kinds <= {int, float}:
        raise ValueError(f"a number is expected, not the string {value!r}")
    if kinds == {bool} and not isinstance(value, bool):
        raise ValueError(f"true or false is expected, not {value!r}")


def literal_strings(annotation: Any) -> set[str]:
    """The string values of the Literal members of an annotation, when str itself is not one."""
    words: set[str] = set()
    plain_str = False
    for member in _members(annotation):
        if typing.get_origin(member) is Literal:
            words |= {v for v in typing.get_args(member) if isinstance(v, str)}
        elif member is str:
            plain_str = True
    return set() if plain_str else words


def _members(annotation: Any) -> list[Any]:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return [m for a in typing.get_args(annotation) for m in _members(a)]
    if origin is typing.Annotated:
        return _members(typing.get_args(annotation)[0])
    return [annotation]


def list_item_annotation(annotation: Any) -> Any | None:
    """The item type of a ``list[...]`` annotation (through Optional and Annotated), or None."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        found = [list_item_annotation(a) for a in typing.get_args(annotation)]
        return next((f for f in found if f is not None), None)
    if origin is typing.Annotated:
        return list_item_annotation(typing.get_args(annotation)[0])
    if origin in (list, tuple) and typing.get_args(annotation):
        return typing.get_args(annotation)[0]
    return None


def leaf_types(annotation: Any, scalars_only: bool = False) -> set[Any]:
    """The plain types an annotation admits (unions and Literal values flattened); object = any.

    ``scalars_only`` leaves out the list and tuple members of a union (for a scalar value)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        members = [
            a
            for a in typing.get_args(annotation)
            if not (scalars_only and list_item_annotation(a) is not None)
        ]
        return set().union(*(leaf_types(a) for a in members)) if members else {object}
    if origin is Literal:
        return {type(v) for v in typing.get_args(annotation)}
    if origin is typing.Annotated:
        return leaf_types(typing.get_args(annotation)[0])
    if isinstance(annotation, type) and annotation in (int, float, bool, str, type(None)):
        return {annotation}
    return {object}  # containers, models, enums: pydantic's own checks apply
