"""Reading a large HDF5 or memory-mapped array in blocks of bounded size (frames, or rows of one)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

BLOCK_ELEMENTS = 4 * 1024 * 1024  # about 16 MB of float32 per block


def iter_blocks(
    data: Any, frames: np.ndarray | None = None, max_elements: int = BLOCK_ELEMENTS
) -> Iterator[tuple[np.ndarray, int, np.ndarray]]:
    """Blocks of ``data`` (frames along axis 0, only ``frames`` when given: increasing indices)
    as ``(frame_ids, start, block)``: ``block[j, k, ...]`` is ``data[frame_ids[j], start + k, ...]``.

    Whole frames are read together up to ``max_elements``; a larger frame (one 16k x 32k
    projection) is read a few slices of axis 1 at a time, so memory stays bounded by
    ``max_elements`` or one slice of axis 1, whichever is larger, whatever the declared shape.
    """
    shape = tuple(int(n) for n in data.shape)
    index = np.arange(shape[0]) if frames is None else np.asarray(frames, dtype=np.int64)
    per_frame = int(np.prod(shape[1:], dtype=np.int64)) if len(shape) > 1 else 1
    if per_frame <= max_elements or len(shape) < 2:
        step = max(1, max_elements // max(1, per_frame))
        for at in range(0, len(index), step):
            chunk = index[at : at + step]
            lo, hi = int(chunk[0]), int(chunk[-1]) + 1
            block = data[lo:hi] if hi - lo == len(chunk) else data[chunk.tolist()]
            yield chunk, 0, np.asarray(block)
        return
    per_slice = int(np.prod(shape[2:], dtype=np.int64))
    step = max(1, max_elements // max(1, per_slice))
    for frame in index:
        for start in range(0, shape[1], step):
            block = np.asarray(data[int(frame), start : start + step])
            yield np.array([frame]), start, block[None]


def first_non_finite(data: Any, frames: np.ndarray | None = None) -> list[int] | None:
    """The index of the first NaN or Inf of ``data`` (float data; None when all are finite),
    read block by block. A float64 sum is NaN or Inf exactly when a value is (float32 values
    cannot overflow it), so a clean block costs one pass without a boolean temporary."""
    for frame_ids, start, block in iter_blocks(data, frames):
        if np.isfinite(block.sum(dtype=np.float64)):
            continue
        bad = np.argwhere(~np.isfinite(block))[0]
        where = [int(frame_ids[int(bad[0])])]
        if len(bad) > 1:
            where.append(start + int(bad[1]))
        return where + [int(b) for b in bad[2:]]
    return None


def max_abs(data: Any, frames: np.ndarray | None = None) -> float:
    """The largest |value| of ``data`` (0 for empty data), read block by block."""
    peak = 0.0
    for _, _, block in iter_blocks(data, frames):
        if block.size:  # max and min, not abs: no temporary, no overflow at an int's minimum
            peak = max(peak, abs(float(block.max())), abs(float(block.min())))
    return peak


def read_all(data: Any, frames: np.ndarray | None = None) -> None:
    """Read every block once (integer data: a corrupt chunk or failed checksum raises here)."""
    for _ in iter_blocks(data, frames):
        pass
