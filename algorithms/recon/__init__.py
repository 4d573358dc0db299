"""Classic reconstruction: FBP/FDK, SIRT, SART/OS-SART, CGLS and TV by the PDHG engine."""

from algorithms.recon.cgls import cgls
from algorithms.recon.fbp import FILTERS, fbp
from algorithms.recon.functions import (
    BlockFunction,
    ConvexFunction,
    IndicatorBox,
    L1Norm,
    L2Data,
    L21Norm,
    NonNegative,
    ScaledFunction,
    ZeroFunction,
)
from algorithms.recon.pdhg import BlockOperator, pdhg
from algorithms.recon.result import ReconResult
from algorithms.recon.sart import sart, subset_order
from algorithms.recon.sirt import sirt
from algorithms.recon.tv import tv

__all__ = [
    "FILTERS",
    "BlockFunction",
    "BlockOperator",
    "ConvexFunction",
    "IndicatorBox",
    "L1Norm",
    "L21Norm",
    "L2Data",
    "NonNegative",
    "ReconResult",
    "ScaledFunction",
    "ZeroFunction",
    "cgls",
    "fbp",
    "pdhg",
    "sart",
    "sirt",
    "subset_order",
    "tv",
]
