"""Files an HDF5 file makes its reader open: external links, virtual-dataset sources, external storage.

HDF5 lets a small file stand for data elsewhere on the machine that reads it. A service that
accepts files from clients must know these references before it reads: an uploaded 4 KB file
with an external link to ``/data/other_user/scan.h5`` would otherwise be reconstructed from a
file the client may not read. ``external_references`` lists them without following any.

Where HDF5 looks for a target is not always where the name says: a relative name is tried
against the search-path variables (``HDF5_EXT_PREFIX``, ``HDF5_VDS_PREFIX``) and the reading
process's working directory before the referring file's folder, external storage is relative to
the working directory only, and an absolute name that does not exist is retried as its bare file
name. So ``unsafe_references`` trusts a reference only when the file HDF5 will actually open is
the one the check resolved (it exists, and no earlier candidate of HDF5's search does), and it
follows the references of referenced HDF5 files too (a chain is only as safe as its last link).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import h5py

MAX_REFERENCED_FILES = 64  # files followed through chains of references before giving up


@dataclass(frozen=True)
class ExternalReference:
    """One reference: ``kind`` (``external link``, ``virtual dataset``, ``external storage``),
    the object that holds it, the name as written (``name``) and the file it names (``target``,
    a relative name resolved against the referring file's folder)."""

    kind: str
    where: str
    target: Path
    name: str = ""

    @property
    def relative(self) -> bool:
        return bool(self.name) and not Path(self.name).is_absolute()


@dataclass(frozen=True)
class UnsafeReference:
    """A reference refused, with the reason in words (for the error message)."""

    reference: ExternalReference
    reason: str


class VirtualCycle(ValueError):
    """A virtual dataset whose source is a virtual dataset of the same file (HDF5 recurses on it)."""


def _resolve(name: str, base: Path) -> Path:
    path = Path(name)
    return (path if path.is_absolute() else base / path).resolve()


def check_virtual_sources(dset: h5py.Dataset) -> None:
    """Raise VirtualCycle when ``dset`` maps a virtual dataset of its own file (itself included):
    reading such a chain makes HDF5 recurse until the process dies."""
    if not dset.is_virtual:
        return
    for source in dset.virtual_sources():
        if source.file_name not in (".", ""):
            continue
        target = dset.file.get(source.dset_name)
        if target is None or (isinstance(target, h5py.Dataset) and target.is_virtual):
            raise VirtualCycle(
                f"{dset.name} is a virtual dataset mapping {source.dset_name} of the same file, "
                "which is itself virtual or missing"
            )


def external_references(path: Path) -> list[ExternalReference]:
    """Every reference of the HDF5 file ``path`` to another file (the file itself excluded).
    Raises VirtualCycle for a virtual dataset that maps a virtual dataset of the same file."""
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
                    target = _resolve(link.filename, base)
                    found.append(ExternalReference("external link", where, target, link.filename))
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
        check_virtual_sources(dset)
        for source in dset.virtual_sources():
            if source.file_name in (".", ""):  # the same file
                continue
            target = _resolve(source.file_name, base)
            if target != itself:
                refs.append(ExternalReference("virtual dataset", where, target, source.file_name))
    for name, _offset, _size in dset.external or ():
        raw = name.decode() if isinstance(name, bytes) else str(name)
        refs.append(ExternalReference("external storage", where, _resolve(raw, base), raw))
    return refs


def unsafe_references(path: Path, roots: list[Path]) -> list[UnsafeReference]:
    """The references reachable from ``path`` that a reader could not be kept inside ``roots``
    with: a target outside every root, a relative name, a target that does not exist (HDF5
    then searches elsewhere) or is not a regular file. Referenced HDF5 files inside the roots
    are scanned in turn, up to ``MAX_REFERENCED_FILES``."""
    real_roots = [Path(r).resolve() for r in roots]
    unsafe: list[UnsafeReference] = []
    visited = {Path(path).resolve()}
    pending = [Path(path)]
    while pending and not unsafe:
        for ref in external_references(pending.pop()):
            reason = _refusal(ref, real_roots)
            if reason:
                unsafe.append(UnsafeReference(ref, reason))
                continue
            if ref.kind != "external storage" and ref.target not in visited:
                if len(visited) >= MAX_REFERENCED_FILES:
                    unsafe.append(
                        UnsafeReference(ref, f"more than {MAX_REFERENCED_FILES} files referenced")
                    )
                    break
                visited.add(ref.target)
                pending.append(ref.target)
    return unsafe


PREFIX_VARIABLES = {"external link": "HDF5_EXT_PREFIX", "virtual dataset": "HDF5_VDS_PREFIX"}


def _earlier_candidates(ref: ExternalReference) -> list[Path]:
    """Files HDF5 tries before ``ref.target`` for a relative name: the prefix variable's folders
    and the working directory (external storage: the working directory is the only place)."""
    folders = [Path(p) for p in os.environ.get(PREFIX_VARIABLES.get(ref.kind, ""), "").split(":")]
    return [(folder / ref.name) for folder in folders if str(folder) not in ("", ".")] + [
        Path.cwd() / ref.name
    ]


def _refusal(ref: ExternalReference, real_roots: list[Path]) -> str:
    """Why ``ref`` cannot be trusted, or the empty string."""
    if not any(ref.target.is_relative_to(root) for root in real_roots):
        return f"to {ref.target}, outside the allowed roots"
    if not ref.target.is_file():
        return (
            f"to {ref.target}, which is not an existing regular file (HDF5 would look for "
            f"{Path(ref.name or ref.target).name!r} elsewhere)"
        )
    if ref.relative and ref.kind == "external storage":
        return (
            f"by the relative name {ref.name!r}, which HDF5 resolves against the reading "
            "process's working directory, not the file's folder; write the absolute path"
        )
    if ref.relative:
        for candidate in _earlier_candidates(ref):
            if candidate.exists() and candidate.resolve() != ref.target:
                return (
                    f"by the relative name {ref.name!r}, which HDF5 may resolve to {candidate} "
                    f"(its search path or the server's working directory) instead of "
                    f"{ref.target}; write the absolute path"
                )
    return ""


def references_outside(path: Path, roots: list[Path]) -> list[ExternalReference]:
    """The references of ``path`` (and of the files it references) that are not safe to follow
    within ``roots`` (``unsafe_references`` without the reasons)."""
    return [u.reference for u in unsafe_references(path, roots)]
