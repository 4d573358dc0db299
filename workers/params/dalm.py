"""Parameters and catalogue entry of DALM, segmentation straight from a 2D sinogram (torch-free)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import ConfigDict, Field

from workers.params.base import AlgorithmEntry, AlgorithmParams

VERSION = "1.3.0"  # 1.3.0: k-means starts that keep a faint body beside a dense insert


class DALMParams(AlgorithmParams):
    """Deformable attenuation-labelled mesh (paper A); defaults from its §VI-B. Lengths in pixels."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    materials: Annotated[int, Field(ge=2, le=16, description="labels including the background")] = 2
    init: Literal["auto", "tv", "tv_image", "fbp", "circle"] = Field(
        "auto", description="initial segmentation (auto: tv_image, pixel TV + k-means)"
    )
    l0: Annotated[float, Field(ge=1.0, le=64.0, description="initial mesh edge length (px)")] = 4.0
    alpha: Annotated[float, Field(ge=0.0, le=1e6, description="graph-TV weight (eq. 11)")] = 8.0
    pdhg_iterations: Annotated[int, Field(ge=1, le=5000)] = 200
    l1: Annotated[float, Field(ge=1.0, le=64.0, description="average edge length (px)")] = 4.0
    lam: Annotated[
        float, Field(ge=0.0, le=1e6, alias="lambda", description="curve length weight")
    ] = 0.3
    tau: Annotated[float, Field(gt=0.0, le=10.0, description="step size of eq. 7")] = 0.2
    iterations: Annotated[int, Field(ge=1, le=5000, description="at most this many iterations")] = (
        500
    )
    tol: Annotated[
        float, Field(ge=0.0, le=10.0, description="stop under this mean displacement (px)")
    ] = 0.005
    circle_radius: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.5
    relabel_every: Annotated[
        int, Field(ge=0, le=1000, description="label moves every n (0 = off)")
    ] = 10
    tv_weights: Annotated[
        list[Annotated[float, Field(gt=0.0, le=1.0)]],
        Field(
            min_length=1,
            max_length=6,
            description="init tv_image/auto: one start per TV weight (x mean|A^T p|); "
            "the lowest final energy (eq. 3) is kept",
        ),
    ] = [0.01, 0.003, 0.001]
    sampling: Literal["edge", "vertex"] = Field(
        "edge",
        description="residual in eq. 7: integrated along interface edges (edge) or sampled at "
        "vertices (vertex, the paper's form)",
    )
    edge_points: Annotated[
        int, Field(ge=1, le=16, description="sampling=edge: Gauss points per interface edge")
    ] = 4
    wedge_lambda: bool = Field(
        True, description="limited angle: lambda * (largest angle gap / 30 deg)^2 above 30 deg"
    )


ENTRIES = [
    AlgorithmEntry(
        name="dalm",
        version=VERSION,
        uses_device=False,
        square_pixels=True,
        summary="DALM: multi-material 2D segmentation from the sinogram with topology changes",
        params=DALMParams,
        pipeline="workers.pipelines.dalm:run",
        queue="cpu",
        geometry_types=("parallel2d", "fan2d"),
    )
]
