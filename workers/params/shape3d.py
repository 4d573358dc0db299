"""Parameters and catalogue entry of shape3d, surfaces straight from 3D projections (torch-free)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from workers.params.base import AlgorithmEntry, AlgorithmParams


class Shape3DParams(AlgorithmParams):
    """Shape from projections (paper B); defaults from its §5.1. Lengths in the normalised domain."""

    template: Literal["sphere", "torus", "nested"] = Field(
        "sphere",
        description="initial surface: icosphere (genus 0), torus (genus 1), nested spheres",
    )
    radius: Annotated[
        float,
        Field(gt=0.0, lt=1.0, description="template radius, fraction of half the field of view"),
    ] = 0.4
    iterations: Annotated[int, Field(ge=1, le=5000)] = 500
    learning_rate: Annotated[
        float, Field(gt=0.0, le=1.0, description="Adam step, halved at 80%")
    ] = 0.01
    laplacian: Annotated[float, Field(ge=0.0, le=1e4, description="alpha, eq. 9 weight")] = 10.0
    edge: Annotated[float, Field(ge=0.0, le=1e4, description="beta, eq. 10 weight (1-32)")] = 4.0
    flatten: Annotated[float, Field(ge=0.0, le=1e4, description="gamma, eq. 11 weight")] = 0.01
    nesting: Annotated[
        float,
        Field(ge=0.0, le=1e7, description="weight of the nested-part non-intersection penalty"),
    ] = 1000.0
    optimizer: Literal["adam", "largesteps"] = Field(
        "adam",
        description="Adam on vertices (the paper) or Adam on (I + lambda L) x (Nicolet 2021)",
    )
    smoothing: Annotated[
        float, Field(ge=0.0, le=1e4, description="lambda of the large-steps preconditioner")
    ] = 20.0
    remesh_at: Annotated[
        list[int], Field(max_length=16, description="iterations of isotropic remeshing")
    ] = [60, 120, 180]
    target_faces: Annotated[
        int, Field(ge=100, le=500_000, description="faces after the first remesh")
    ] = 20000
    attenuations: Annotated[
        list[float] | None,
        Field(max_length=8, description="initial attenuation per label >= 1 (None: least squares)"),
    ] = None
    voxelize: bool = Field(False, description="also write segmentation.h5 on the volume grid")


ENTRIES = [
    AlgorithmEntry(
        name="shape3d",
        version="1.0.0",
        summary="Shape from projections: closed surfaces and attenuations fitted to 3D projections",
        params=Shape3DParams,
        pipeline="workers.pipelines.shape3d:run",
        queue="cpu",
    )
]
