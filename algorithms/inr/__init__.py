"""Coordinate-network (SIREN) reconstruction with the ray-direction regulariser (paper C)."""

from algorithms.inr.fit import (
    PRESETS,
    FitSettings,
    ImplicitVolume,
    SirenResult,
    fit_siren,
    project,
    ray_regulariser,
)
from algorithms.inr.network import Siren, SirenConfig, count_parameters
from algorithms.inr.rays import RaySet, make_ray_set, sample_points

__all__ = [
    "PRESETS",
    "FitSettings",
    "ImplicitVolume",
    "RaySet",
    "Siren",
    "SirenConfig",
    "SirenResult",
    "count_parameters",
    "fit_siren",
    "make_ray_set",
    "project",
    "ray_regulariser",
    "sample_points",
]
