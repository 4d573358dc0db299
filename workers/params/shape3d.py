"""Parameters and catalogue entry of shape3d, surfaces straight from 3D projections (torch-free)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, ValidationInfo, field_validator

from workers.params.base import AlgorithmEntry, AlgorithmParams

VERSION = "1.0.0"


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
    torus_tube: Annotated[
        float,
        Field(
            gt=0.0,
            lt=1.2,
            description="torus template tube radius as a fraction of `radius` (authors: 0.6)",
        ),
    ] = 0.3
    iterations: Annotated[int, Field(ge=1, le=5000)] = 500
    learning_rate: Annotated[
        float, Field(gt=0.0, le=1.0, description="Adam step, halved at 80%")
    ] = 0.01
    laplacian: Annotated[float, Field(ge=0.0, le=1e4, description="alpha, eq. 9 weight")] = 10.0
    laplacian_noise_ref: Annotated[
        float,
        Field(
            ge=0.0,
            le=10.0,
            description="alpha is scaled by 1 + (eta / this)^2 * 491520 / M, eta the relative "
            "noise level estimated from the data, M the number of measurements (491520 = 30 "
            "angles of 128 x 128); 0 = the plain alpha",
        ),
    ] = 0.08
    detector_supersample: Annotated[
        int,
        Field(
            ge=1,
            le=4,
            description="each detector pixel modelled as the mean of s x s rays (1: its centre "
            "ray); about s^2 slower where it acts",
        ),
    ] = 2
    offset_refit_px: Annotated[
        float,
        Field(
            ge=0.0,
            le=4.0,
            description="after the fit, one offset along the normals within +- this many "
            "detector pixels and the attenuations re-fitted to the data (undoes the Laplacian's "
            "shrinkage); 0 = off; not with the limited-tilt isotropic rule",
        ),
    ] = 0.4
    supersample_tail: bool = Field(
        True,
        description="use the s x s detector model only after the learning-rate halving (the "
        "last 20 %), where its bias correction matters; false: in every iteration",
    )
    average_tail: bool = Field(
        True,
        description="the result is the mean of the iterates after the learning-rate halving "
        "(Polyak averaging) instead of the last iterate",
    )
    edge: Annotated[
        float | None,
        Field(
            ge=0.0,
            le=1e4,
            description="beta, eq. 10 weight (1-32); default 4, or 1 for template=nested (the "
            "benchmarked value: at 4 a nested fit tangled after the first remesh)",
        ),
    ] = None
    edge_tangential: bool = Field(
        True,
        description="the edge term moves vertices only within the surface (evens edge lengths "
        "without shrinking thin parts); false: the paper's eq. 10 gradient in full",
    )
    curvature_reference: bool = Field(
        True,
        description="after the last remesh, the Laplacian penalises departures from the "
        "surface's own smoothed curvature rather than all curvature (no flattening of tight "
        "bends); false: the paper's eq. 9 throughout",
    )
    curvature_reference_passes: Annotated[
        int,
        Field(
            ge=0,
            le=64,
            description="rounds of neighbour averaging that smooth the curvature reference "
            "(a kernel of about 0.9 sqrt(passes) edges)",
        ),
    ] = 16
    flatten: Annotated[
        float,
        Field(
            ge=0.0,
            le=1e4,
            description="gamma, eq. 11 weight; acts until the curvature reference starts "
            "(throughout with curvature_reference=false)",
        ),
    ] = 0.01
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
        list[Annotated[int, Field(ge=1, le=5000)]],
        Field(max_length=16, description="iterations of isotropic remeshing (1-5000)"),
    ] = [60, 120, 180]
    target_faces: Annotated[
        int, Field(ge=100, le=500_000, description="faces after the first remesh")
    ] = 20000
    attenuations: Annotated[
        list[float] | None,
        Field(
            max_length=8,
            description="attenuation per label >= 1 (None: least squares); initial or fixed",
        ),
    ] = None
    fit_attenuations: bool = Field(
        True,
        description="fit the attenuations jointly; false holds the given attenuations fixed "
        "(known materials: recommended at limited tilt)",
    )
    radius_from_mass: bool = Field(
        True,
        description="with known attenuations (fit_attenuations=false, parallel beam) the template "
        "radius follows from the projection mass instead of `radius`",
    )
    align_template: bool = Field(
        True,
        description="parallel beam over >= 90 deg: centre the template on the object's centroid "
        "and turn a torus into the object's plane (moments from the projections)",
    )
    attenuation_estimate: Literal["joint", "isotropic"] = Field(
        "isotropic",
        description="how fitted attenuations are estimated: jointly with the surfaces, or "
        "(tilt range < 90 deg, parallel beam) with each surface's extent along the beam set to "
        "its in-plane lateral extent",
    )
    voxelize: bool = Field(False, description="also write segmentation.h5 on the volume grid")

    def edge_weight(self) -> float:
        """The edge weight used: ``edge``, or the template's default."""
        if self.edge is not None:
            return self.edge
        return 1.0 if self.template == "nested" else 4.0

    @field_validator("attenuations")
    @classmethod
    def _one_attenuation_per_label(
        cls, values: list[float] | None, info: ValidationInfo
    ) -> list[float] | None:
        if values is None:
            return None
        if any(m < 0 for m in values):
            raise ValueError("attenuations must be >= 0")
        template = info.data.get("template")
        expected = {"sphere": 1, "torus": 1, "nested": 2}.get(str(template))
        if expected is not None and len(values) != expected:
            raise ValueError(
                f"template {template!r} has {expected} label(s): "
                f"{expected} attenuation(s) expected, got {len(values)}"
            )
        return values

    @field_validator("fit_attenuations")
    @classmethod
    def _fixed_needs_values(cls, fit: bool, info: ValidationInfo) -> bool:
        # attenuations is declared before this field, so it is validated and in info.data
        # unless it failed (then that error is the one to report)
        if not fit and "attenuations" in info.data and info.data["attenuations"] is None:
            raise ValueError("fit_attenuations=false needs the attenuations")
        return fit


ENTRIES = [
    AlgorithmEntry(
        name="shape3d",
        version=VERSION,
        summary="Shape from projections: closed surfaces and attenuations fitted to 3D projections",
        params=Shape3DParams,
        pipeline="workers.pipelines.shape3d:run",
        queue="cpu",
        geometry_types=("parallel3d", "cone3d"),
    )
]
