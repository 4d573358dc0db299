"""Synthetic datasets with known truth: exact analytic line integrals (or a fine image), seeded noise.

No inverse crime: data come from the analytic line integrals of the phantom's shapes
(``algorithms.phantoms.analytic``) along the rays of ``algorithms.rays.ray_bundle``, or from an
image at least twice as fine as the reconstruction grid sampled along the rays with linear
interpolation (``image_line_integrals``), never from the projector we reconstruct with.

Noise (seeded by ``SimulationRequest.seed``):
- relative Gaussian (the thesis's): p~ = p + e with e Gaussian and scaled so that
  eta = ||e||_2 / ||p||_2 exactly (DALM paper sec. VI-D);
- Poisson from ``photons`` N0 incident per ray: raw counts I ~ Poisson(N0 exp(-p)) + dark, plus
  flat frames ~ Poisson(N0) + dark and dark frames ~ Poisson(dark), so readers run flat/dark
  correction and -log (the pre-processing path).

Extensible: ``PHANTOM_MODULES`` lists provider modules; each exposes
``PHANTOMS: dict[str, Callable[[SimulationRequest], SimulatedData]]``. A provider returns the
noise-free line integrals in ``SimulatedData.clean`` and leaves ``data`` None; ``simulate`` then
adds the requested noise (a provider that models its own noise sets ``data`` itself). Providers
that do not exist (yet) are skipped.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from algorithms.geometry import (
    Cone3D,
    Fan2D,
    Geometry,
    Parallel2D,
    Parallel3D,
    VolumeGrid,
)

PHANTOM_MODULES: tuple[str, ...] = (
    "algorithms.phantoms.library",  # Shepp-Logan, material and topology phantoms
    "algorithms.spectral.phantoms",
    "algorithms.shape3d.phantoms",
    "algorithms.inr.phantoms",
)

GeometryKind = Literal["parallel2d", "fan2d", "parallel3d", "cone3d"]


@dataclass(frozen=True)
class SimulationRequest:
    """What to simulate.

    ``geometry``: acquisition and reconstruction grid (the truth is rasterised on
    ``geometry.volume``). ``noise``: relative Gaussian level eta = ||e|| / ||p|| (0 = none).
    ``photons``: incident photons per ray N0 for Poisson noise with flat/dark fields (None = no
    Poisson; not combinable with ``noise``). ``seed``: seeds every random choice (noise, and random
    phantoms such as the foam). ``supersample``: sub-samples per voxel axis of the truth raster
    (halved for 3D phantoms).
    ``flats`` / ``darks``: number of flat and dark frames written with Poisson data;
    ``dark_counts``: mean dark signal. ``options``: provider-specific settings (e.g. ``holes``).
    """

    geometry: Geometry
    noise: float = 0.0
    photons: float | None = None
    seed: int = 0
    supersample: int = 4
    flats: int = 10
    darks: int = 10
    dark_counts: float = 10.0
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not math.isfinite(self.noise) or self.noise < 0:
            raise ValueError(f"noise must be >= 0, got {self.noise!r}")
        if self.photons is not None:
            if not math.isfinite(self.photons) or self.photons <= 0:
                raise ValueError(f"photons must be positive, got {self.photons!r}")
            if self.noise > 0:
                raise ValueError("choose Gaussian noise or Poisson photons, not both")
        if self.supersample < 1:
            raise ValueError("supersample must be >= 1")
        if self.flats < 1 or self.darks < 1:
            raise ValueError("at least one flat and one dark frame are needed")
        if self.dark_counts < 0:
            raise ValueError("dark_counts must be >= 0")


@dataclass
class SimulatedData:
    """A simulated dataset and its truth.

    ``clean``: noise-free line integrals, float32, ``geometry.data_shape`` ((angles, det) in 2D,
    (angles, rows, cols) in 3D) or (bins, *data_shape) for spectral data.
    ``data``: what the file stores: noisy line integrals (float32), or raw counts when
    ``raw`` is True (then ``flat`` and ``dark`` hold (frames, rows, cols) fields).
    ``volume``: truth attenuation image on ``geometry.volume`` ((bins, ...) when spectral);
    ``labels`` (uint8, 0 = background), ``attenuations`` (per label; (labels, bins) spectral) and
    ``materials`` (a name per label) when the phantom has materials.
    ``energies_kev``: spectral bin centres; ``meta``: JSON-safe notes (phantom name, noise, ...).
    """

    geometry: Geometry
    clean: np.ndarray
    data: np.ndarray | None = None
    raw: bool = False
    flat: np.ndarray | None = None
    dark: np.ndarray | None = None
    volume: np.ndarray | None = None
    labels: np.ndarray | None = None
    attenuations: np.ndarray | None = None
    materials: tuple[str, ...] | None = None
    energies_kev: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------- geometries
def default_geometry(
    kind: GeometryKind | str = "parallel2d",
    size: int = 128,
    angles: int | None = None,
    arc_deg: float | None = None,
    units: str = "mm",
) -> Geometry:
    """A square (cubic) grid of ``size`` unit voxels seen by a detector that covers it.

    Angles: ``angles`` evenly over ``arc_deg`` (endpoint excluded); defaults 180 angles over 180
    degrees (parallel) or 360 (fan/cone). Fan/cone: source at 2 x size, detector at size from the
    axis (magnification 1.5), detector wide enough for the grid's inscribed disk.
    """
    if size < 4:
        raise ValueError(f"size must be >= 4, got {size}")
    fan = kind in ("fan2d", "cone3d")
    arc = float(arc_deg if arc_deg is not None else (360.0 if fan else 180.0))
    count = int(angles if angles is not None else 180)
    if count < 1:
        raise ValueError("the angle list is empty")
    theta = tuple(np.deg2rad(np.linspace(0.0, arc, count, endpoint=False)))
    if kind in ("parallel2d", "fan2d"):
        vol = VolumeGrid(shape=(size, size), voxel_size=(1.0, 1.0))
    else:
        vol = VolumeGrid(shape=(size, size, size), voxel_size=(1.0, 1.0, 1.0))
    if kind == "parallel2d":
        return Parallel2D(angles=theta, det_count=size, volume=vol, units=units)
    if kind == "parallel3d":
        return Parallel3D(angles=theta, det_rows=size, det_cols=size, volume=vol, units=units)
    so, od = 2.0 * size, 1.0 * size
    mag = (so + od) / so
    # the inscribed disk of radius size/2 subtends a half-angle asin(r / so) at the source
    half = so * math.tan(math.asin(0.5 * size / so)) * mag
    width = int(math.ceil(2 * half * 1.02))
    if kind == "fan2d":
        return Fan2D(
            angles=theta,
            det_count=width,
            source_origin=so,
            origin_detector=od,
            volume=vol,
            units=units,
        )
    if kind == "cone3d":
        rows = int(math.ceil(size * mag * 1.15))
        return Cone3D(
            angles=theta,
            det_rows=rows,
            det_cols=width,
            source_origin=so,
            origin_detector=od,
            volume=vol,
            units=units,
        )
    raise ValueError(f"unknown geometry type {kind!r}")


# ----------------------------------------------------------------------------- noise
def add_gaussian_noise(clean: np.ndarray, eta: float, rng: np.random.Generator) -> np.ndarray:
    """p + e with Gaussian e scaled so that ||e|| / ||p|| = eta exactly (float32)."""
    p = np.asarray(clean, dtype=np.float64)
    if eta == 0:
        return p.astype(np.float32)
    e = rng.standard_normal(p.shape)
    norm_p = float(np.linalg.norm(p))
    e *= eta * norm_p / max(float(np.linalg.norm(e)), 1e-300)
    return (p + e).astype(np.float32)


def poisson_counts(
    clean: np.ndarray,
    photons: float,
    rng: np.random.Generator,
    flats: int,
    darks: int,
    dark_counts: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw projections, flat and dark frames (Data Exchange layout (frames, rows, cols)).

    projections I = Poisson(N0 exp(-p)) + Poisson(dark); flats Poisson(N0) + Poisson(dark);
    darks Poisson(dark). uint16 when every count fits, float32 otherwise.
    """
    p = np.asarray(clean, dtype=np.float64)
    p3 = p[:, None, :] if p.ndim == 2 else p  # 2D sinograms as (angles, 1, det)
    frame = p3.shape[1:]
    proj = rng.poisson(photons * np.exp(-p3)) + rng.poisson(dark_counts, size=p3.shape)
    flat = rng.poisson(photons, size=(flats, *frame)) + rng.poisson(dark_counts, (flats, *frame))
    dark = rng.poisson(dark_counts, size=(darks, *frame))
    top = max(int(proj.max(initial=0)), int(flat.max(initial=0)), int(dark.max(initial=0)))
    dtype = np.uint16 if top < 65535 else np.float32
    return proj.astype(dtype), flat.astype(dtype), dark.astype(dtype)


def apply_noise(request: SimulationRequest, sim: SimulatedData) -> SimulatedData:
    """Fill ``sim.data`` from ``sim.clean`` with the request's noise (unless a provider did)."""
    if sim.data is not None:
        return sim
    rng = np.random.default_rng(request.seed)
    meta = {**sim.meta, "noise_eta": request.noise, "photons": request.photons}
    if request.photons is not None:
        if sim.clean.ndim != len(sim.geometry.data_shape):
            raise ValueError("Poisson data with flat/dark fields are only written for one channel")
        proj, flat, dark = poisson_counts(
            sim.clean, request.photons, rng, request.flats, request.darks, request.dark_counts
        )
        return replace(sim, data=proj, raw=True, flat=flat, dark=dark, meta=meta)
    return replace(sim, data=add_gaussian_noise(sim.clean, request.noise, rng), meta=meta)


# ----------------------------------------------------------------------------- line integrals
def phantom_line_integrals(shapes_integrals: Callable, ndim: int, geometry: Geometry) -> np.ndarray:
    """Exact integrals of a phantom along every ray of ``geometry`` (float64, data_shape).

    ``shapes_integrals(origins, directions)`` integrates the phantom; a 2D phantom seen by a 3D
    geometry is extruded along z (an infinitely long prism): its integral along a 3D unit ray
    is the 2D integral along the ray's xy projection divided by the projection's length.
    """
    from algorithms.rays import ray_bundle

    origins, directions = ray_bundle(geometry)
    if ndim == geometry.ndim:
        return shapes_integrals(origins, directions)
    if ndim == 2 and geometry.ndim == 3:
        d_xy = directions[..., :2]
        length = np.linalg.norm(d_xy, axis=-1)
        return shapes_integrals(origins[..., :2], d_xy / length[..., None]) / length
    raise ValueError(f"a {ndim}D phantom cannot be seen by a {geometry.type} geometry")


def image_line_integrals(
    image: np.ndarray, grid: VolumeGrid, geometry: Geometry, step: float = 0.5
) -> np.ndarray:
    """Line integrals of a voxel image along the rays of ``geometry`` (float64, data_shape).

    Samples ``image`` (on ``grid``, which should be at least twice as fine as the reconstruction
    grid) with linear interpolation every ``step`` voxels along each ray, inside the grid's box:
    a ray-driven discretisation different from the Joseph projectors used to reconstruct.
    """
    from scipy.ndimage import map_coordinates

    from algorithms.rays import ray_bundle

    img = np.asarray(image, dtype=np.float64)
    if img.shape != grid.shape:
        raise ValueError(f"image shape {img.shape} differs from the grid's {grid.shape}")
    if grid.ndim != geometry.ndim:
        raise ValueError("image and geometry must have the same dimension")
    origins, directions = ray_bundle(geometry)
    flat_o = origins.reshape(-1, grid.ndim)
    flat_d = directions.reshape(-1, grid.ndim)
    sizes_xyz = np.asarray(grid.voxel_size[::-1])
    half = 0.5 * np.asarray(grid.shape[::-1]) * sizes_xyz  # box half-widths x, y[, z]
    ds = step * float(min(grid.voxel_size))
    radius = float(np.linalg.norm(half))
    # every ray: parameter t centred on its closest point to the origin, over the bounding sphere
    t0 = -np.einsum("ij,ij->i", flat_o, flat_d)
    ts = np.arange(-radius, radius + ds, ds)
    out = np.zeros(len(flat_o))
    n = grid.shape
    chunk = max(1, 2_000_000 // len(ts))
    for s in range(0, len(flat_o), chunk):
        o, d, tc = flat_o[s : s + chunk], flat_d[s : s + chunk], t0[s : s + chunk]
        pts = o[:, None, :] + (tc[:, None, None] + ts[None, :, None]) * d[:, None, :]
        # world -> fractional array indices (row index runs against y)
        coords = [(pts[..., 0] / sizes_xyz[0]) + (n[-1] - 1) / 2.0]
        coords.append((n[-2] - 1) / 2.0 - pts[..., 1] / sizes_xyz[1])
        if grid.ndim == 3:
            coords.append(pts[..., 2] / sizes_xyz[2] + (n[0] - 1) / 2.0)
        idx = np.stack(coords[::-1])  # array order (z,) row, col
        vals = map_coordinates(img, idx.reshape(grid.ndim, -1), order=1, mode="constant", cval=0.0)
        out[s : s + chunk] = vals.reshape(len(o), len(ts)).sum(axis=1) * ds
    return out.reshape(origins.shape[:-1])


# ----------------------------------------------------------------------------- phantoms
def simulate_labelled_phantom(phantom: Any, request: SimulationRequest) -> SimulatedData:
    """Noise-free data and truth of a ``LabelledPhantom`` (normalised frame) fitted to the grid.

    The unit disk of the phantom maps onto half the grid's smaller in-plane extent; a 2D phantom
    in a 3D geometry is extruded along z (every slice the same).
    """
    geo = request.geometry
    grid = geo.volume
    plane = VolumeGrid(shape=grid.shape[-2:], voxel_size=grid.voxel_size[-2:])
    from algorithms.phantoms.labelled import in_plane_radius

    fitted = phantom.fitted_to(grid)
    clean = phantom_line_integrals(fitted.line_integrals, fitted.ndim, geo)
    if fitted.ndim == grid.ndim:
        # 3D: supersample^3 samples per voxel; halving keeps a 128^3 truth to seconds, not minutes
        ss = request.supersample if grid.ndim == 2 else max(1, request.supersample // 2)
        volume = fitted.rasterize(grid, supersample=ss)
        labels = fitted.label_map(grid)
    else:
        volume = np.broadcast_to(
            fitted.rasterize(plane, supersample=request.supersample), grid.shape
        ).copy()
        labels = np.broadcast_to(fitted.label_map(plane), grid.shape).copy()
    warnings = outside_grid_warnings(fitted.shapes, grid)
    if fitted.ndim < grid.ndim:
        warnings += _extrusion_warnings(geo)
    return SimulatedData(
        geometry=geo,
        clean=clean.astype(np.float32),
        volume=volume.astype(np.float32),
        labels=labels,
        attenuations=np.asarray(fitted.attenuations, dtype=np.float32),
        materials=tuple(fitted.materials),
        # world length of one normalised phantom unit (the phantom's radius on this grid)
        meta={
            "phantom": phantom.name,
            "phantom_radius": in_plane_radius(grid),
            "warnings": warnings,
        },
    )


def _extrusion_warnings(geometry: Any) -> list[str]:
    """A 2D phantom in a 3D geometry is an endless prism along z: rays that leave the grid
    through its top or bottom (every cone beam; a parallel detector taller than the grid) still
    cross it, so the data hold parts the truth's slices lack (35 % apart on a default cone)."""
    half_z = 0.5 * geometry.volume.shape[0] * geometry.volume.voxel_size[0]
    if geometry.type == "parallel3d":
        reach = 0.5 * geometry.det_rows * geometry.det_spacing[0]
        if reach <= half_z * (1 + 1e-6):
            return []
        where = f"its detector rows reach z = ±{reach:.4g}"
    else:
        where = "its oblique rays leave the grid through its top and bottom"
    return [
        f"the 2D phantom is extruded along z without end and {where}, beyond the volume's "
        f"±{half_z:.4g}: those parts are in the data but not in the truth (use a 3D phantom)"
    ]


def outside_grid_warnings(shapes: Iterable[Any], grid: VolumeGrid) -> list[str]:
    """A note per world axis along which the phantom's shapes reach beyond the grid's box.

    The data integrate the whole object (the "long object" of a real scan), but the truth is
    rasterised on the grid only: a user comparing against it should know (e.g. a 3D phantom in
    a volume of a few slices).
    """
    from algorithms.phantoms.analytic import _bounding_box

    shape_list = list(shapes)
    if not shape_list:
        return []
    boxes = [_bounding_box(s) for s in shape_list]
    low = np.min([b[0] for b in boxes], axis=0)
    high = np.max([b[1] for b in boxes], axis=0)
    half = 0.5 * np.asarray(grid.shape[::-1], float) * np.asarray(grid.voxel_size[::-1], float)
    notes = []
    for axis, name in enumerate("xyz"[: len(low)]):
        reach = max(-low[axis], high[axis])
        if reach > half[axis] * (1 + 1e-6):
            notes.append(
                f"the phantom reaches {name} = ±{reach:.4g} beyond the volume's ±{half[axis]:.4g}: "
                "its parts outside the grid are in the data but not in the truth"
            )
    return notes


def available_phantoms(
    modules: Iterable[str] = PHANTOM_MODULES,
) -> dict[str, Callable[[SimulationRequest], SimulatedData]]:
    """Every phantom of the provider modules that exist, by name (first provider wins a clash)."""
    found: dict[str, Callable[[SimulationRequest], SimulatedData]] = {}
    for name in modules:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            # skip a provider (or its package) that does not exist; a provider that exists but
            # fails to import is a bug and is raised
            if exc.name is not None and (name == exc.name or name.startswith(exc.name + ".")):
                continue
            raise
        for key, provider in getattr(module, "PHANTOMS", {}).items():
            found.setdefault(key, provider)
    return found


def simulate(phantom: str, request: SimulationRequest) -> SimulatedData:
    """Simulate the named phantom (see ``available_phantoms``) with the request's noise."""
    provider = None
    for module in PHANTOM_MODULES:  # import providers one by one: most requests need only the first
        provider = available_phantoms((module,)).get(phantom)
        if provider is not None:
            break
    if provider is None:
        known = ", ".join(sorted(available_phantoms()))
        raise ValueError(f"unknown phantom {phantom!r}; known: {known}")
    sim = provider(request)
    expected = tuple(request.geometry.data_shape)
    if tuple(sim.clean.shape[-len(expected) :]) != expected:
        raise ValueError(
            f"phantom {phantom!r} produced data of shape {sim.clean.shape}, geometry says {expected}"
        )
    sim = apply_noise(request, sim)
    sim.meta.setdefault("phantom", phantom)
    sim.meta["seed"] = request.seed
    return sim


def simulate_dataset(
    phantom: Any,
    geometry: Geometry,
    noise: float = 0.0,
    photons: float | None = None,
    seed: int = 0,
    poisson: float | None = None,
    **options: Any,
) -> SimulatedData:
    """Convenience: ``phantom`` is a name or a ``LabelledPhantom``; returns noisy data and truth.

    ``poisson`` is the architecture page's name for ``photons`` (incident photons per ray).
    """
    if poisson is not None:
        if photons is not None and photons != poisson:
            raise ValueError("give photons or poisson, not both")
        photons = poisson
    request = SimulationRequest(
        geometry=geometry, noise=noise, photons=photons, seed=seed, options=options
    )
    if isinstance(phantom, str):
        return simulate(phantom, request)
    sim = simulate_labelled_phantom(phantom, request)
    return apply_noise(request, sim)
