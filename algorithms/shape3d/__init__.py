"""Shape from projections: a differentiable mesh projector and surface fitting (paper B)."""
