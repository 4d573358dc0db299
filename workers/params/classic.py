"""Parameters and catalogue entries of the classic reconstructions: FBP, SIRT, SART, CGLS, TV (torch-free)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import ConfigDict, Field

from workers.params.base import AlgorithmEntry, AlgorithmParams

MAX_ITERATIONS = 10_000
FilterName = Literal["ram-lak", "shepp-logan", "cosine", "hamming", "hann"]
SubsetOrderName = Literal["random", "golden", "sequential"]
PIPELINE = "workers.pipelines.classic:run"


class FBPParams(AlgorithmParams):
    """Filtered backprojection (FDK for cone beam); parallel3d slice by slice."""

    filter: FilterName = Field("ram-lak", description="ramp filter window")


class SIRTParams(AlgorithmParams):
    """SIRT: x <- x + relaxation C A^T R (y - A x), then max(x, 0) when nonneg."""

    iterations: Annotated[int, Field(ge=1, le=MAX_ITERATIONS)] = 100
    relaxation: Annotated[float, Field(gt=0.0, lt=2.0)] = 1.0
    nonneg: bool = True


class SARTParams(AlgorithmParams):
    """SART / OS-SART: one sweep over angle subsets per iteration, in random or golden order."""

    iterations: Annotated[int, Field(ge=1, le=1000, description="sweeps over all subsets")] = 1
    subsets: Annotated[int, Field(ge=1, le=100_000)] | None = Field(
        None, description="number of subsets (default: one angle per subset)"
    )
    relaxation: Annotated[float, Field(gt=0.0, lt=2.0)] = 1.0
    order: SubsetOrderName = "random"
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 0
    nonneg: bool = True


class CGLSParams(AlgorithmParams):
    """CGLS on min ||A x - y||: the iteration count is the regulariser."""

    iterations: Annotated[int, Field(ge=1, le=MAX_ITERATIONS)] = 20
    tol: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0


class TVParams(AlgorithmParams):
    """Isotropic TV + non-negativity by PDHG: min 1/2 ||A x - y||^2 + lambda TV(x)."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    lam: Annotated[float, Field(ge=0.0, le=1e12)] | None = Field(
        None,
        alias="lambda",
        description="TV weight; default: lambda_relative times a data-derived scale",
    )
    lambda_relative: Annotated[float, Field(ge=0.0, le=100.0)] = Field(
        0.01, description="used when lambda is not given (scale-free across data magnitudes)"
    )
    iterations: Annotated[int, Field(ge=1, le=MAX_ITERATIONS)] = 300
    tol: Annotated[float, Field(ge=0.0, le=1.0)] = 1e-5
    nonneg: bool = True


ENTRIES = [
    AlgorithmEntry(
        "fbp",
        "1.0.0",
        "Filtered backprojection / FDK",
        FBPParams,
        PIPELINE,
        slab_separable=True,
        takes_rows=True,
    ),
    AlgorithmEntry(
        "sirt",
        "1.0.0",
        "Simultaneous iterative reconstruction",
        SIRTParams,
        PIPELINE,
        slab_separable=True,
        takes_rows=True,
    ),
    AlgorithmEntry("sart", "1.0.0", "SART / OS-SART", SARTParams, PIPELINE, takes_rows=True),
    AlgorithmEntry(
        "cgls",
        "1.0.0",
        "Conjugate gradient least squares",
        CGLSParams,
        PIPELINE,
        slab_separable=True,
        takes_rows=True,
    ),
    AlgorithmEntry(
        "tv",
        "1.0.0",
        "Total-variation regularised reconstruction (PDHG)",
        TVParams,
        PIPELINE,
        slab_separable=True,
        takes_rows=True,
    ),
]
