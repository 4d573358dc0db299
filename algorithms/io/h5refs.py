"""Files an HDF5 file makes its reader open: external links, virtual-dataset sources, external storage.

HDF5 lets a small file stand for data elsewhere on the machine that reads it. A service that
accepts files from clients must know these references before it reads: an uploaded 4 KB file
with an external link to ``/data/other_user/scan.h5`` would otherwise be reconstructed from a
file the client may not read. ``external_references`` lists them without following any.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import h5py


@dataclass(frozen=True)
class ExternalReference:
    """One reference: ``kind`` (``external link``, ``virtual dataset``, ``external storage``),
    the object that holds it, and the file it names (relative names resolved against the
    referring file's folder, as HDF5 does first)."""

    kind: str
    where: str
    target: Path


def _resolve(name: str, base: Path) -> Path:
    path = Path(name)
    return (path if path.is_absolute() else base / path).resolve()


def external_references(path: Path) -> list[ExternalReference]:
    """Every reference of the HDF5 file ``path`` to another file (the file itself excluded)."""
    base = Path(path).resolve().parent
    found: list[ExternalReference] = []
    with h5py.File(path, "r") as f:
        pending: list[tuple[str, h5py.Group]] = [("/", f)]
        seen: set[int] = set()
        while pending:
            prefix, group = pending.pop()
            for name in group:
                where = f"{prefix.rstrip('/')}/{name}"
                link = group.get(name, getlink=True)
                if isinstance(link, h5py.ExternalLink):
                    found.append(
                        ExternalReference("external link", where, _resolve(link.filename, base))
                    )
                    continue  # not followed
                if isinstance(link, h5py.SoftLink):
                    continue  # points inside this file; its target is listed where it lives
                obj = group.get(name)
                if isinstance(obj, h5py.Group):
                    key = obj.id.__hash__()
                    if key not in seen:
                        seen.add(key)
                        pending.append((where, obj))
                elif isinstance(obj, h5py.Dataset):
                    found.extend(_dataset_references(obj, where, base, Path(path).resolve()))
    return found


def _dataset_references(
    dset: h5py.Dataset, where: str, base: Path, itself: Path
) -> list[ExternalReference]:
    refs = []
    if dset.is_virtual:
        for source in dset.virtual_sources():
            if source.file_name in (".", ""):  # the same file
                continue
            target = _resolve(source.file_name, base)
            if target != itself:
                refs.append(ExternalReference("virtual dataset", where, target))
    for name, _offset, _size in dset.external or ():
        raw = name.decode() if isinstance(name, bytes) else str(name)
        refs.append(ExternalReference("external storage", where, _resolve(raw, base)))
    return refs


def references_outside(path: Path, roots: list[Path]) -> list[ExternalReference]:
    """The references of ``path`` whose target lies outside every one of ``roots``."""
    real_roots = [Path(r).resolve() for r in roots]
    return [
        ref
        for ref in external_references(path)
        if not any(ref.target.is_relative_to(root) for root in real_roots)
    ]
