"""Atomic file writes: a temporary file in the target folder, renamed into place on success."""

from __future__ import annotations

import os
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

PROC_STATUS = Path("/proc/self/status")
_UMASK_FLIP = threading.Lock()


def current_umask() -> int:
    """The process umask, read without changing it where the system allows.

    Linux reports it in ``/proc/self/status`` (``Umask:`` line, kernel 4.7+). Elsewhere it can only
    be read by setting it and setting it back, which is process-global: the lock serialises our
    own writers, not other code that creates files in the meantime.
    """
    try:
        for line in PROC_STATUS.read_text(encoding="ascii").splitlines():
            if line.startswith("Umask:"):
                return int(line.split(":", 1)[1].strip(), 8)
    except (OSError, ValueError):
        pass
    with _UMASK_FLIP:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


@contextmanager
def atomic_write_path(final: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; ``os.replace`` it onto ``final`` if the block succeeds.

    The temporary file lives in the same folder so the rename is atomic on POSIX; on failure it is
    removed and ``final`` is left untouched. Workers use it as ``workers.pipelines.context.atomic_path``,
    so no reader ever sees a half-written artifact. The result gets the mode of any new file,
    ``0o666 & ~umask`` (``mkstemp`` creates 0600, which other beamline users could not read).
    """
    final_path = Path(final)
    final_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final_path.name}.", suffix=".part", dir=final_path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # after the block: a writer may have replaced the temporary file with its own
        os.chmod(tmp_path, 0o666 & ~current_umask())
        os.replace(tmp_path, final_path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()
