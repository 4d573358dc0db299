"""The algorithm catalogue: every ``ENTRIES`` list found in ``workers/params/*.py``, by name."""

from __future__ import annotations

import importlib
import pkgutil
from functools import cache

import workers.params as params_pkg
from workers.params.base import AlgorithmEntry


@cache
def catalog() -> dict[str, AlgorithmEntry]:
    """All algorithms by name (modules in workers/params declare ``ENTRIES: list[AlgorithmEntry]``)."""
    found: dict[str, AlgorithmEntry] = {}
    for info in sorted(pkgutil.iter_modules(params_pkg.__path__), key=lambda m: m.name):
        if info.name == "base":
            continue
        module = importlib.import_module(f"{params_pkg.__name__}.{info.name}")
        for entry in getattr(module, "ENTRIES", []):
            if entry.name in found:
                raise RuntimeError(f"algorithm {entry.name!r} declared twice")
            found[entry.name] = entry
    return dict(sorted(found.items()))


def get_entry(name: str) -> AlgorithmEntry:
    """The entry for ``name``; KeyError naming the known algorithms otherwise."""
    entries = catalog()
    if name not in entries:
        raise KeyError(f"unknown algorithm {name!r}; known: {', '.join(entries)}")
    return entries[name]


def load_pipeline(entry: AlgorithmEntry):  # noqa: ANN201 - returns the pipeline function
    """Import the pipeline function of ``entry`` (worker side only: it may import torch)."""
    module_name, func_name = entry.pipeline.split(":")
    return getattr(importlib.import_module(module_name), func_name)
