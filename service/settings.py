"""The settings dependency: one ``Settings`` per app, injected with ``Depends(get_settings)``."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from workers.settings import ApiKeySpec, Settings

__all__ = ["ApiKeySpec", "Settings", "SettingsDep", "get_settings"]


async def get_settings(request: Request) -> Settings:
    """The settings the app was created with (tests build apps with their own)."""
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]
