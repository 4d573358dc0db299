"""Pipeline of DALM: load a 2D sinogram, segment it, write segmentation.h5, mesh.glb, alm.json, convergence.json."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from algorithms.dalm import alm_to_json, dalm
from algorithms.dalm.solver import DALMParams as SolverParams
from algorithms.geometry import Fan2D, Parallel2D
from algorithms.io.datasets import DatasetError, load_dataset
from algorithms.io.gltf import MeshPart, write_mesh_glb
from algorithms.io.outputs import write_convergence, write_json, write_segmentation
from workers.params.dalm import VERSION, DALMParams
from workers.pipelines.context import JobContext

_LOAD, _WRITE = 0.05, 0.95


def solver_params(params: DALMParams) -> SolverParams:
    """The algorithm's frozen options from the published parameters."""
    return SolverParams(
        materials=params.materials,
        init=params.init,
        l0=params.l0,
        alpha=params.alpha,
        pdhg_iterations=params.pdhg_iterations,
        l1=params.l1,
        lam=params.lam,
        tau=params.tau,
        max_iterations=params.iterations,
        tol=params.tol,
        circle_radius=params.circle_radius,
        relabel_every=params.relabel_every,
        wedge_lambda=params.wedge_lambda,
        tv_weights=tuple(params.tv_weights),
        sampling=params.sampling,
        edge_points=params.edge_points,
    )


def run(ctx: JobContext, params: DALMParams) -> dict[str, Any]:
    """Load ``ctx.dataset_path`` (``ctx.geometry`` overriding), run DALM, write the contract's
    outputs under ``ctx.outdir``; return a JSON-safe summary."""
    started = time.perf_counter()
    ctx.progress(stage="load", fraction=0.0, message=ctx.dataset_path.name)  # no server paths
    ds = load_dataset(ctx.dataset_path, geometry=ctx.geometry)
    if ds.kind != "projections" or not isinstance(ds.geometry, Parallel2D | Fan2D):
        raise ValueError(
            f"dalm segments 2D single-channel sinograms (parallel2d or fan2d), got "
            f"{ds.kind} data in a {ds.geometry.type} geometry"
        )
    voxel = ds.geometry.volume.voxel_size
    if abs(voxel[0] - voxel[1]) > 1e-9 * max(voxel):
        # the mesh lives in pixel units: bad input for this algorithm, found before any work
        raise DatasetError(f"dalm needs square pixels, got volume voxel_size {list(voxel)}")
    ctx.progress(stage="load", fraction=_LOAD, message=f"data {list(ds.data.shape)}")
    result = dalm(
        np.asarray(ds.data),
        ds.geometry,
        solver_params(params),
        callback=ctx.callback("deform", _LOAD, _WRITE),
    )
    alm = result.alm.ordered_by_attenuation()
    pixel = float(ds.geometry.volume.voxel_size[0])
    units = ds.geometry.units
    shape = (int(ds.geometry.volume.shape[0]), int(ds.geometry.volume.shape[1]))
    labels = alm.rasterize(shape)
    mu_world = alm.attenuations / pixel
    ctx.progress(stage="write", fraction=_WRITE, message="segmentation.h5")
    write_segmentation(
        ctx.artifact("segmentation.h5"),
        labels,
        mu_world,
        geometry_json=ds.geometry_json,
        extra_attrs={
            "algorithm": "dalm",
            "algorithm_version": VERSION,
            "params": params.model_dump(mode="json", by_alias=True),
        },
    )
    parts = []
    areas = alm.label_areas() * pixel**2
    for label in range(alm.num_labels):
        faces = alm.triangles[alm.labels == label]
        if len(faces) == 0:
            continue
        used, local = np.unique(faces, return_inverse=True)
        parts.append(
            MeshPart(
                name="background" if label == 0 else f"label_{label}",
                vertices=alm.vertices[used] * pixel,
                faces=local.reshape(-1, 3),
                label=label,
                attenuation=float(mu_world[label]),
                volume=float(areas[label]),
            )
        )
    write_mesh_glb(ctx.artifact("mesh.glb"), parts, units=units)
    write_json(ctx.artifact("alm.json"), alm_to_json(alm, pixel, units))
    seconds = time.perf_counter() - started
    final = result.convergence[-1] if result.convergence else {}
    write_convergence(
        ctx.artifact("convergence.json"),
        result.convergence,
        iterations=len(result.convergence),
        seconds=seconds,
        timings=result.timings,
        attenuations=mu_world.tolist(),
        starts=result.starts,
    )
    ctx.progress(stage="done", fraction=1.0, message=f"{len(result.convergence)} iterations")
    return {
        "iterations": len(result.convergence),
        "attenuations": [float(m) for m in mu_world],
        # a label no triangle holds any more was merged away: its attenuation is not a result
        "labels_present": [int(k) for k in np.unique(alm.labels)],
        "residual": float(final.get("residual", 0.0)),
        "triangles": int(len(alm.triangles)),
        "vertices": int(len(alm.vertices)),
        "seconds": seconds,
        "center_offset_used": ds.meta.get("center_offset_used"),
        "center_offset_method": ds.meta.get("center_offset_method"),
        "starts": result.starts,
        "warnings": list(ds.meta.get("warnings", [])),
    }
