"""The algorithms a deployment offers: the catalogue, plus the diagnostic ones when enabled."""

from __future__ import annotations

import os

from workers.catalog import catalog
from workers.params.base import AlgorithmEntry


def diagnostics_enabled() -> bool:
    return os.environ.get("TOMOSEG_DIAGNOSTICS", "").lower() in ("1", "true", "yes", "on")


def entries(diagnostics: bool | None = None) -> dict[str, AlgorithmEntry]:
    """Every algorithm by name; ``diagnostics`` None reads ``TOMOSEG_DIAGNOSTICS``."""
    found = dict(catalog())
    if diagnostics if diagnostics is not None else diagnostics_enabled():
        from workers.diagnostic import ENTRIES

        for entry in ENTRIES:
            found.setdefault(entry.name, entry)
    return dict(sorted(found.items()))


def find(name: str, diagnostics: bool | None = None) -> AlgorithmEntry | None:
    return entries(diagnostics).get(name)
