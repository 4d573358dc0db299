"""Paper D Table 1's iteration counts per method and view count (torch-free, for the service)."""

from __future__ import annotations

import math

METHODS = ("linf_vtv", "tnv", "tv", "sirt")

# Paper D Table 1: iterations per method and number of projections.
PAPER_ITERATIONS: dict[int, dict[str, int]] = {
    7: {"sirt": 80, "tv": 550, "tnv": 750, "linf_vtv": 550},
    12: {"sirt": 80, "tv": 550, "tnv": 600, "linf_vtv": 500},
    36: {"sirt": 100, "tv": 400, "tnv": 500, "linf_vtv": 400},
    360: {"sirt": 150, "tv": 400, "tnv": 400, "linf_vtv": 400},
}


def default_iterations(method: str, num_projections: int) -> int:
    """Table 1's count for the row nearest ``num_projections`` (on a log scale)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    row = min(PAPER_ITERATIONS, key=lambda n: abs(math.log(n) - math.log(max(1, num_projections))))
    return PAPER_ITERATIONS[row][method]
