"""Atomic file writes: a temporary file in the target folder, renamed into place on success."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_write_path(final: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; ``os.replace`` it onto ``final`` if the block succeeds.

    The temporary file lives in the same folder so the rename is atomic on POSIX; on failure it is
    removed and ``final`` is left untouched. Workers use it as ``workers.pipelines.context.atomic_path``,
    so no reader ever sees a half-written artifact.
    """
    final_path = Path(final)
    final_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final_path.name}.", suffix=".part", dir=final_path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, final_path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()
