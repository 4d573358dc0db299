"""Files by id under one storage root: datasets, job outputs, and their artifact listings."""

from __future__ import annotations

import hashlib
import json
import mimetypes
import os
import shutil
from pathlib import Path
from typing import Any

MEDIA_TYPES = {
    ".h5": "application/x-hdf5",
    ".json": "application/json",
    ".glb": "model/gltf-binary",
    ".npy": "application/octet-stream",
    ".png": "image/png",
    ".txt": "text/plain",
}
CHUNK = 4 * 1024 * 1024


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def file_identity(path: Path) -> dict[str, int]:
    """What tells a file rewritten in place from the one validated: inode, size, mtime and
    ctime (ns; a writer can put the mtime back, not the ctime, which that very change sets)."""
    st = os.stat(path)
    return {
        "dev": st.st_dev,
        "ino": st.st_ino,
        "size": st.st_size,
        "mtime_ns": st.st_mtime_ns,
        "ctime_ns": st.st_ctime_ns,
    }


def media_type(name: str) -> str:
    suffix = Path(name).suffix.lower()
    return MEDIA_TYPES.get(suffix) or mimetypes.guess_type(name)[0] or "application/octet-stream"


class Storage:
    """``root/datasets/<id>/<file>``, ``root/jobs/<id>/<artifact>``, ``root/uploads/<id>``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root).resolve()
        for sub in ("datasets", "jobs", "uploads"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        # Network filesystems (NFS, Lustre) break HDF5's file locks; workers may share this root.
        os.environ.setdefault("HDF5_USE_FILE_LOCKING", "FALSE")

    def dataset_dir(self, dataset_id: str) -> Path:
        return self.root / "datasets" / dataset_id

    def job_dir(self, job_id: str) -> Path:
        return self.root / "jobs" / job_id

    def upload_path(self, upload_id: str) -> Path:
        return self.root / "uploads" / upload_id

    def remove_dataset(self, dataset_id: str, strict: bool = False) -> None:
        """Delete a dataset's folder; ``strict`` raises OSError when that fails (else ignored)."""
        _remove_tree(self.dataset_dir(dataset_id), strict)

    def remove_job(self, job_id: str, strict: bool = False) -> None:
        """Delete a job's folder; ``strict`` raises OSError when that fails (else ignored)."""
        _remove_tree(self.job_dir(job_id), strict)

    def artifacts(self, job_id: str) -> list[dict[str, Any]]:
        """Finished artifacts of a job (temporary ``.part`` files and hidden names are never listed)."""
        folder = self.job_dir(job_id)
        if not folder.is_dir():
            return []
        index_path = folder / ".index.json"
        try:
            index: dict[str, Any] = json.loads(index_path.read_text())
        except (OSError, ValueError):
            index = {}
        found, changed = [], False
        for path in sorted(folder.iterdir()):
            if not path.is_file() or path.name.startswith(".") or path.name.endswith(".part"):
                continue
            stat = path.stat()
            cached = index.get(path.name)
            # Hashing a multi-GB volume per listing is too slow: cache by size and mtime.
            if not cached or cached.get("stamp") != [stat.st_size, stat.st_mtime_ns]:
                cached = {"stamp": [stat.st_size, stat.st_mtime_ns], "sha256": sha256_file(path)}
                index[path.name] = cached
                changed = True
            found.append(
                {
                    "name": path.name,
                    "media_type": media_type(path.name),
                    "size": stat.st_size,
                    "sha256": cached["sha256"],
                }
            )
        if changed:
            tmp = folder / f".index.json.{os.getpid()}.tmp"
            tmp.write_text(json.dumps(index))
            os.replace(tmp, index_path)
        return found

    def artifact_path(self, job_id: str, name: str) -> Path | None:
        """The file of artifact ``name``, or None (names with separators never resolve)."""
        if "/" in name or "\\" in name or name.startswith(".") or name.endswith(".part"):
            return None
        path = self.job_dir(job_id) / name
        return path if path.is_file() else None


def _remove_tree(folder: Path, strict: bool) -> None:
    if not strict:
        shutil.rmtree(folder, ignore_errors=True)
        return
    try:
        shutil.rmtree(folder)
    except FileNotFoundError:
        pass  # already gone: what was asked for
