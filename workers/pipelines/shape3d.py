"""Pipeline of shape3d: load 3D projections, fit surfaces, write mesh.glb, result.json, convergence.json (and segmentation.h5)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from algorithms.geometry import Cone3D, Parallel3D
from algorithms.io.datasets import DatasetError, load_dataset
from algorithms.io.gltf import MeshPart as GltfPart
from algorithms.io.gltf import write_mesh_glb
from algorithms.io.outputs import write_convergence, write_json, write_segmentation
from algorithms.shape3d.moments import silhouette_radius
from algorithms.shape3d.raycast import voxelize
from algorithms.shape3d.reconstruct import (
    ShapeOptions,
    ShapeResult,
    normalisation_scale,
    reconstruct_shape,
)
from workers.params.shape3d import VERSION, Shape3DParams
from workers.pipelines.context import JobContext

_LOAD, _WRITE = 0.05, 0.95
PART_NAMES = {"nested": {1: "shell", 2: "core"}}


def shape_options(params: Shape3DParams) -> ShapeOptions:
    """The algorithm's frozen options from the published parameters."""
    return ShapeOptions(
        template=params.template,
        radius=params.radius,
        torus_tube=params.torus_tube,
        iterations=params.iterations,
        learning_rate=params.learning_rate,
        lr_halve_at=int(round(0.8 * params.iterations)),
        average_from=int(round(0.8 * params.iterations)) if params.average_tail else 0,
        laplacian=params.laplacian,
        laplacian_noise_ref=params.laplacian_noise_ref,
        detector_supersample=params.detector_supersample,
        detector_supersample_from=None if params.supersample_tail else 0,
        offset_refit_px=params.offset_refit_px,
        edge=params.edge_weight(),
        edge_tangential=params.edge_tangential,
        curvature_reference=params.curvature_reference,
        curvature_reference_passes=params.curvature_reference_passes,
        flatten=params.flatten,
        nesting=params.nesting,
        optimizer=params.optimizer,
        smoothing=params.smoothing,
        remesh_at=tuple(params.remesh_at),
        target_faces=params.target_faces,
        attenuations=None if params.attenuations is None else tuple(params.attenuations),
        estimate_attenuation=params.attenuations is None,
        fit_attenuations=params.fit_attenuations,
        attenuation_estimate=params.attenuation_estimate,
        radius_from_mass=params.radius_from_mass,
        align_template=params.align_template,
    )


def label_volume(result: ShapeResult, geometry: Parallel3D | Cone3D) -> np.ndarray:
    """uint8 labels on the geometry's volume grid: outer parts first, nested parts over them."""
    labels = np.zeros(geometry.volume.shape, dtype=np.uint8)
    for part in sorted(result.parts, key=lambda p: p.outside != 0):
        labels[voxelize(part.vertices, part.faces, geometry.volume)] = part.inside
    return labels


def run(ctx: JobContext, params: Shape3DParams) -> dict[str, Any]:
    """Load ``ctx.dataset_path`` (``ctx.geometry`` overriding), fit the surfaces, write the
    contract's outputs under ``ctx.outdir``; return a JSON-safe summary."""
    started = time.perf_counter()
    ctx.progress(stage="load", fraction=0.0, message=ctx.dataset_path.name)  # no server paths
    ds = load_dataset(ctx.dataset_path, geometry=ctx.geometry)
    if ds.kind != "projections" or not isinstance(ds.geometry, Parallel3D | Cone3D):
        raise ValueError(
            f"shape3d fits surfaces to 3D projections (parallel3d or cone3d), got {ds.kind} data "
            f"in a {ds.geometry.type} geometry"
        )
    geometry = ds.geometry
    if min(ds.data.shape[-2:]) < 2:
        raise DatasetError(
            f"shape3d needs projections of at least 2 x 2 pixels (rows x columns), got "
            f"{ds.data.shape[-2]} x {ds.data.shape[-1]}"
        )
    if not float(np.max(ds.data, initial=0.0)) > 0:
        raise DatasetError(
            "the projections hold no attenuation (no value above 0): there is no object to fit "
            "a surface to"
        )
    ctx.progress(stage="load", fraction=_LOAD, message=f"data {list(ds.data.shape)}")
    result = reconstruct_shape(
        np.asarray(ds.data, dtype=np.float32),
        geometry,
        shape_options(params),
        device=params.device,
        callback=ctx.callback("deform", _LOAD, _WRITE),
    )
    ctx.progress(stage="write", fraction=_WRITE, message="mesh.glb")
    units = geometry.units
    names = PART_NAMES.get(params.template, {})
    volumes = result.volumes()
    parts = [
        GltfPart(
            name=names.get(p.inside, f"label_{p.inside}"),
            vertices=p.vertices,
            faces=p.faces,
            label=p.inside,
            attenuation=result.attenuations[p.inside],
            volume=volumes[p.inside],
        )
        for p in result.parts
    ]
    write_mesh_glb(ctx.artifact("mesh.glb"), parts, units=units)
    nesting = [e for e in result.events if e.get("event") == "nesting_check"]
    summary: dict[str, Any] = {
        "algorithm": "shape3d",
        "template": params.template,
        "units": units,
        "attenuations": {str(k): v for k, v in result.attenuations.items()},
        "volumes": {str(k): v for k, v in volumes.items()},
        "surface_volumes": {str(p.inside): float(p.volume) for p in result.parts},
        "faces": {str(p.inside): int(len(p.faces)) for p in result.parts},
        "broken_pixels": result.broken_pixels,
        "nesting_ok": all(e["ok"] for e in nesting) if nesting else None,
        "edge_used": params.edge_weight(),
        "center_offset_used": ds.meta.get("center_offset_used"),
        "center_offset_method": ds.meta.get("center_offset_method"),
        "events": result.events,
    }
    notes = _warnings(summary)
    if notes:  # a failed fit: say whether the template's size was far from the object's
        span = silhouette_radius(ds.data, geometry, normalisation_scale(geometry))
        if span is not None and abs(span - params.radius) > 0.2 * params.radius:
            notes.append(
                f"the template (radius {params.radius:g} of half the field of view) was far "
                f"from the object's size: its projections span a radius of about {span:.2f}; "
                f"try radius={min(span, 0.95):.2f}"
            )
    summary["warnings"] = list(ds.meta.get("warnings", [])) + notes
    if params.voxelize:
        labels = label_volume(result, geometry)
        mu = np.zeros(int(labels.max(initial=0)) + 1 if labels.size else 1, dtype=np.float32)
        for k, v in result.attenuations.items():
            if k < mu.size:
                mu[k] = v
        write_segmentation(
            ctx.artifact("segmentation.h5"),
            labels,
            mu,
            geometry_json=ds.geometry_json,
            extra_attrs={
                "algorithm": "shape3d",
                "algorithm_version": VERSION,
                "params": params.model_dump(mode="json", by_alias=True),
            },
        )
    seconds = time.perf_counter() - started
    summary["seconds"] = seconds
    write_json(ctx.artifact("result.json"), summary)
    final = result.convergence[-1] if result.convergence else {}
    write_convergence(
        ctx.artifact("convergence.json"),
        result.convergence,
        iterations=len(result.convergence),
        seconds=seconds,
        broken_pixels_final=result.broken_pixels,
        events=result.events,
    )
    ctx.progress(stage="done", fraction=1.0, message=f"{len(result.convergence)} iterations")
    return {
        "iterations": len(result.convergence),
        "residual": float(final.get("residual", 0.0)),
        "attenuations": summary["attenuations"],
        "volumes": summary["volumes"],
        "nesting_ok": summary["nesting_ok"],
        "edge_used": summary["edge_used"],
        "center_offset_used": summary["center_offset_used"],
        "center_offset_method": summary["center_offset_method"],
        "warnings": summary["warnings"],
        "seconds": seconds,
    }


def _warnings(summary: dict[str, Any]) -> list[str]:
    """A fit that finished but cannot be trusted says so (a tangled or inverted mesh)."""
    notes = []
    if summary["nesting_ok"] is False:
        notes.append("the nested surfaces intersect (nesting check failed): the fit is unreliable")
    negative = [k for k, v in summary["volumes"].items() if v < 0]
    if negative:
        notes.append(
            f"material volume of label(s) {', '.join(negative)} is negative (a surface turned "
            "inside out): the fit diverged; try a smaller edge or learning_rate"
        )
    return notes
