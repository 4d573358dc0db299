"""Scale-out of slice-separable parallel3d jobs: split detector rows into slabs, assemble one volume.h5."""

from __future__ import annotations

import json
from typing import Any

from workers.pipelines.context import atomic_path
from workers.storage import Storage
from workers.store import JobRow


def split_rows(rows: int, slab_rows: int) -> list[tuple[int, int]]:
    """Half-open row ranges [lo, hi) of at most ``slab_rows`` rows covering ``range(rows)``."""
    if rows < 1 or slab_rows < 1:
        raise ValueError(f"need rows >= 1 and slab_rows >= 1, got {rows}, {slab_rows}")
    count = -(-rows // slab_rows)
    # Balanced slabs (sizes differ by at most one), so no worker gets a tiny remainder.
    edges = [round(i * rows / count) for i in range(count + 1)]
    return [(edges[i], edges[i + 1]) for i in range(count)]


def _describe_whole(attrs: dict[str, Any], slices: int, ordered: list[JobRow]) -> None:
    """Turn the first slab's ``geometry`` and ``rows`` attributes into the whole volume's."""
    lo, hi = ordered[0].rows_lo or 0, ordered[-1].rows_hi
    if "file:geometry" in attrs:
        geometry = json.loads(attrs["file:geometry"])
        if isinstance(geometry.get("detector"), dict) and hi is not None:
            geometry["detector"]["rows"] = hi - lo
        if isinstance(geometry.get("volume"), dict) and geometry["volume"].get("shape"):
            geometry["volume"]["shape"] = [slices, *geometry["volume"]["shape"][1:]]
        attrs["file:geometry"] = json.dumps(geometry)
    if "file:rows" in attrs:
        # The slabs cover every detector row: report what a one-piece run reports (no slab).
        attrs["file:rows"] = json.dumps(None)


def assemble(storage: Storage, parent_id: str, children: list[JobRow]) -> dict[str, Any]:
    """Stack each slab's ``volume.h5`` along z into the parent's ``volume.h5`` (atomic)."""
    import h5py
    import numpy as np

    slab_root = storage.job_dir(parent_id) / ".slabs"
    ordered = sorted(children, key=lambda c: c.rows_lo or 0)
    final = storage.job_dir(parent_id) / "volume.h5"
    first_attrs: dict[str, Any] = {}
    pieces: list[np.ndarray] = []
    for child in ordered:
        path = slab_root / child.id / "volume.h5"
        if not path.is_file():
            # Diagnostic or non-volume pipelines: nothing to stack.
            continue
        with h5py.File(path, "r") as fh:
            pieces.append(np.asarray(fh["volume"], dtype=np.float32))
            if not first_attrs:
                first_attrs = {k: fh["volume"].attrs[k] for k in fh["volume"].attrs}
                first_attrs.update({f"file:{k}": fh.attrs[k] for k in fh.attrs})
    if pieces:
        volume = np.concatenate(pieces, axis=0)
        _describe_whole(first_attrs, volume.shape[0], ordered)
        with atomic_path(final) as tmp:
            with h5py.File(tmp, "w") as fh:
                dset = fh.create_dataset("volume", data=volume)
                for key, value in first_attrs.items():
                    if key.startswith("file:"):
                        fh.attrs[key[5:]] = value
                    else:
                        dset.attrs[key] = value
                fh.attrs["slabs"] = json.dumps([[c.rows_lo, c.rows_hi] for c in ordered])
    for child in ordered:  # slab outputs are intermediate: keep only the assembled volume
        for extra in (slab_root / child.id).glob("*.json"):
            target = storage.job_dir(parent_id) / f"slab{child.rows_lo:05d}_{extra.name}"
            extra.replace(target)
    import shutil

    shutil.rmtree(slab_root, ignore_errors=True)
    return {
        **_merged_summaries([c.summary or {} for c in ordered]),
        "slabs": len(ordered),
        "shape": list(pieces and volume.shape or []),
    }


def _merged_summaries(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """The whole job's summary from its slabs': what they share, summed time, the worst residual."""
    if not summaries:
        return {}
    first = summaries[0]
    merged: dict[str, Any] = {
        key: first[key]
        for key in (
            "algorithm",
            "algorithm_version",
            "center_offset_used",
            "center_offset_estimated",
            "center_offset_method",
        )
        if key in first
    }
    seconds = [float(s["seconds"]) for s in summaries if isinstance(s.get("seconds"), int | float)]
    if seconds:
        merged["seconds"] = round(sum(seconds), 3)  # compute time over all workers
    residuals = [
        float(s["final_relative_residual"])
        for s in summaries
        if isinstance(s.get("final_relative_residual"), int | float)
    ]
    if residuals:
        merged["final_relative_residual"] = max(residuals)
    iterations = [int(s["iterations"]) for s in summaries if isinstance(s.get("iterations"), int)]
    if iterations:
        merged["iterations"] = max(iterations)
    # each slab's warnings once (they mostly repeat the dataset's), in slab order
    notes = [note for s in summaries for note in (s.get("warnings") or [])]
    merged["warnings"] = list(dict.fromkeys(notes))
    return merged
