"""Tomoseg's pure numerics: geometry, projectors, reconstruction and segmentation methods (no HTTP, no queue)."""

__version__ = "0.1.0"
