"""Writers of the input formats (contract §2): Data Exchange (+ spectral), NXtomo, .npy + JSON, truth files.

Used by ``tomoseg simulate`` and by tests; each write is atomic.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from algorithms.io._atomic import atomic_write_path
from algorithms.io.outputs import to_json_safe

PathLike = str | os.PathLike[str]


def _as_frames(data: np.ndarray, spectral: bool) -> np.ndarray:
    """2D sinograms (angles, det) become (angles, 1, det), as the contract stores them."""
    arr = np.asarray(data)
    want = 4 if spectral else 3
    if arr.ndim == want - 1:
        arr = arr[..., None, :]
    if arr.ndim != want:
        raise ValueError(f"data of shape {arr.shape} is neither 2D nor 3D projections")
    return arr


def write_data_exchange(
    path: PathLike,
    data: np.ndarray,
    theta_deg: Sequence[float] | np.ndarray,
    geometry_json: Mapping[str, Any] | None = None,
    white: np.ndarray | None = None,
    dark: np.ndarray | None = None,
    energies_kev: Sequence[float] | np.ndarray | None = None,
    energy_edges_kev: Sequence[float] | np.ndarray | None = None,
) -> Path:
    """APS Data Exchange: ``/exchange/data`` (angles, rows, cols) (2D data: rows == 1),
    ``/exchange/theta`` (degrees), optional ``data_white`` / ``data_dark`` (raw data then), and
    ``/tomoseg/geometry`` (geometry JSON string). With ``energies_kev`` the data are spectral,
    (bins, angles, rows, cols), and ``/exchange/energy_kev`` (+ ``energy_edges_kev``) is written.
    """
    spectral = energies_kev is not None
    frames = _as_frames(data, spectral)
    theta = np.asarray(theta_deg, dtype=np.float64).ravel()
    final = Path(path)
    with atomic_write_path(final) as tmp, h5py.File(tmp, "w") as f:
        ex = f.create_group("exchange")
        # contiguous: a rows slab is then one strided read, not every projection-sized chunk
        ex.create_dataset("data", data=frames)
        ex.create_dataset("theta", data=theta)
        if white is not None:
            ex.create_dataset("data_white", data=_as_frames(white, spectral))
        if dark is not None:
            ex.create_dataset("data_dark", data=_as_frames(dark, spectral))
        if spectral:
            ex.create_dataset("energy_kev", data=np.asarray(energies_kev, dtype=np.float64))
            if energy_edges_kev is not None:
                ex.create_dataset(
                    "energy_edges_kev", data=np.asarray(energy_edges_kev, dtype=np.float64)
                )
        if geometry_json is not None:
            grp = f.create_group("tomoseg")
            grp.create_dataset("geometry", data=json.dumps(to_json_safe(dict(geometry_json))))
    return final


def write_nxtomo(
    path: PathLike,
    projections: np.ndarray,
    angles_deg: Sequence[float] | np.ndarray,
    flats: np.ndarray | None = None,
    darks: np.ndarray | None = None,
    entry: str = "entry",
) -> Path:
    """NeXus NXtomo: ``/entry/instrument/detector/{data,image_key}``, ``/entry/sample/rotation_angle``
    (degrees) and the NXdata group ``/entry/data`` linking them; darks, flats, then projections.
    """
    proj = _as_frames(projections, spectral=False)
    parts = [proj]
    keys = [np.zeros(len(proj), dtype=np.int32)]
    angles = [np.asarray(angles_deg, dtype=np.float64).ravel()]
    for frames, key in ((darks, 2), (flats, 1)):
        if frames is not None:
            fr = _as_frames(frames, spectral=False)
            parts.insert(0, fr)
            keys.insert(0, np.full(len(fr), key, dtype=np.int32))
            angles.insert(0, np.zeros(len(fr)))
    final = Path(path)
    with atomic_write_path(final) as tmp, h5py.File(tmp, "w") as f:
        e = f.create_group(entry)
        e.attrs["NX_class"] = "NXentry"
        e.create_dataset("definition", data="NXtomo")
        det = e.create_group("instrument/detector")
        det.attrs["NX_class"] = "NXdetector"
        det.create_dataset("data", data=np.concatenate(parts).astype(proj.dtype))
        det.create_dataset("image_key", data=np.concatenate(keys))
        sample = e.create_group("sample")
        sample.attrs["NX_class"] = "NXsample"
        rot = sample.create_dataset("rotation_angle", data=np.concatenate(angles))
        rot.attrs["units"] = "degree"
        nxdata = e.create_group("data")
        nxdata.attrs["NX_class"] = "NXdata"
        nxdata["data"] = h5py.SoftLink(f"/{entry}/instrument/detector/data")
        nxdata["image_key"] = h5py.SoftLink(f"/{entry}/instrument/detector/image_key")
        nxdata["rotation_angle"] = h5py.SoftLink(f"/{entry}/sample/rotation_angle")
    return final


def write_npy_with_geometry(
    path: PathLike, data: np.ndarray, geometry_json: Mapping[str, Any]
) -> tuple[Path, Path]:
    """``X.npy`` holding the data and ``X.json`` the geometry beside it."""
    final = Path(path)
    if final.suffix != ".npy":
        raise ValueError(f"expected a .npy path, got {final}")
    with atomic_write_path(final) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(data))
    side = final.with_suffix(".json")
    with atomic_write_path(side) as tmp:
        tmp.write_text(json.dumps(to_json_safe(dict(geometry_json)), indent=2), encoding="utf-8")
    return final, side


def truth_path(path: PathLike) -> Path:
    """``FILE.truth.h5`` beside ``FILE.h5``."""
    p = Path(path)
    return p.with_name(p.name[: -len(p.suffix)] + ".truth.h5" if p.suffix else p.name + ".truth.h5")


def write_truth(
    path: PathLike,
    volume: np.ndarray,
    labels: np.ndarray | None = None,
    attenuations: np.ndarray | None = None,
    materials: Sequence[str] | None = None,
    clean: np.ndarray | None = None,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Ground truth of a simulation: ``/volume`` float32, ``/labels`` uint8, ``/attenuations``
    float32 (per label), ``/materials`` names, ``/clean`` the noise-free line integrals; ``meta``
    as a JSON attribute.
    """
    final = Path(path)
    with atomic_write_path(final) as tmp, h5py.File(tmp, "w") as f:
        f.create_dataset("volume", data=np.asarray(volume, dtype=np.float32), compression="gzip")
        if labels is not None:
            f.create_dataset("labels", data=np.asarray(labels, dtype=np.uint8), compression="gzip")
        if attenuations is not None:
            f.create_dataset("attenuations", data=np.asarray(attenuations, dtype=np.float32))
        if materials is not None:
            f.create_dataset(
                "materials", data=np.asarray(list(materials), dtype=h5py.string_dtype())
            )
        if clean is not None:
            f.create_dataset("clean", data=np.asarray(clean, dtype=np.float32), compression="gzip")
        f.attrs["meta"] = json.dumps(to_json_safe(dict(meta or {})))
    return final


def write_simulated(path: PathLike, sim: Any) -> tuple[Path, Path]:
    """Write an ``algorithms.simulate.SimulatedData``: the Data Exchange file at ``path`` (raw
    counts + flats/darks when Poisson) and its truth at ``FILE.truth.h5``. Returns both paths."""
    from algorithms.geometry_schema import geometry_to_json

    geo_json = geometry_to_json(sim.geometry)
    theta = np.rad2deg(sim.geometry.angles_array())
    data_path = write_data_exchange(
        path,
        sim.data if sim.data is not None else sim.clean,
        theta,
        geometry_json=geo_json,
        white=sim.flat if sim.raw else None,
        dark=sim.dark if sim.raw else None,
        energies_kev=sim.energies_kev,
    )
    truth = write_truth(
        truth_path(path),
        sim.volume if sim.volume is not None else np.zeros(sim.geometry.volume.shape),
        labels=sim.labels,
        attenuations=sim.attenuations,
        materials=sim.materials,
        clean=sim.clean,
        meta={**sim.meta, "geometry": geo_json},
    )
    return data_path, truth
