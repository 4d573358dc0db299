"""API keys (stored as SHA-256), sent as ``Authorization: Bearer``, with scopes read, submit, admin."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request

from service.errors import Problem
from service.settings import SettingsDep

ALL_SCOPES = frozenset({"read", "submit", "admin"})


@dataclass(frozen=True)
class Principal:
    """Who is calling: the key's name (records are owned by it) and its scopes."""

    name: str
    scopes: frozenset[str]

    @property
    def is_admin(self) -> bool:
        return "admin" in self.scopes


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def new_key() -> tuple[str, str]:
    """A fresh random key and its hash (what goes in TOMOSEG_API_KEYS)."""
    key = "tsk_" + secrets.token_urlsafe(32)
    return key, hash_key(key)


async def authenticate(request: Request, settings: SettingsDep) -> Principal:
    """No keys configured (loopback only) = everyone is admin; otherwise a valid Bearer key."""
    if not settings.api_keys:
        return Principal("local", ALL_SCOPES)
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token:
        raise Problem(
            401, "missing Authorization: Bearer <api key>", headers={"WWW-Authenticate": "Bearer"}
        )
    digest = hash_key(token.strip())
    for spec in settings.api_keys:
        if hmac.compare_digest(digest, spec.sha256):
            return Principal(spec.name, frozenset(spec.scopes))
    raise Problem(401, "unknown API key", headers={"WWW-Authenticate": "Bearer"})


def require(scope: str) -> Callable[..., Awaitable[Principal]]:
    """A dependency that needs ``scope`` (admin implies every scope)."""

    async def dependency(principal: Annotated[Principal, Depends(authenticate)]) -> Principal:
        if scope not in principal.scopes and not principal.is_admin:
            raise Problem(403, f"this API key lacks the {scope!r} scope")
        return principal

    return dependency


Reader = Annotated[Principal, Depends(require("read"))]
Submitter = Annotated[Principal, Depends(require("submit"))]
Admin = Annotated[Principal, Depends(require("admin"))]
