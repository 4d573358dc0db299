"""DALM: deformable attenuation-labelled mesh, 2D segmentation straight from the sinogram (paper A)."""

from algorithms.dalm.alm import ALM, alm_to_json, circle_alm, regular_mesh
from algorithms.dalm.solver import DALMParams, DALMResult, dalm, estimate_attenuations

__all__ = [
    "ALM",
    "DALMParams",
    "DALMResult",
    "alm_to_json",
    "circle_alm",
    "dalm",
    "estimate_attenuations",
    "regular_mesh",
]
