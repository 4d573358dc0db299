"""Where a benchmark writes its results: a --quick run never overwrites the full run's file."""

from __future__ import annotations

from pathlib import Path


def results_path(path: Path, default: Path, quick: bool) -> Path:
    """``path``, or for a ``--quick`` run left on the default file, ``<name>_quick.json`` beside
    it: the docs quote the full runs' files, and a smoke test must not replace them."""
    if quick and Path(path) == Path(default):
        return Path(default).with_name(Path(default).stem + "_quick" + Path(default).suffix)
    return Path(path)
