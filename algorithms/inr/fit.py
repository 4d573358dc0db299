"""Fitting a SIREN to projection data with the ray regulariser (paper C eq. 2-6), and sampling it."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np
import torch

from algorithms.geometry import Geometry, VolumeGrid
from algorithms.inr.network import Siren, SirenConfig
from algorithms.inr.rays import (
    RaySet,
    clip_rays,
    domain_half_extent,
    domain_scale,
    make_ray_set,
    sample_points,
)
from algorithms.operators.base import resolve_device
from algorithms.progress import Callback, IterationState, notify

LrSchedule = Literal["constant", "cosine"]


@dataclass(frozen=True, kw_only=True)
class FitSettings:
    """Optimisation settings; the defaults are paper C §3.1 (the ``paper`` preset).

    ``lam`` is λ of eq. 6 (data and lengths in the normalised units of ``ImplicitVolume``).
    R_i sums N - 1 terms of δ^(-1/2) √|Δf| = √|f'| on smooth stretches, so its weight grows
    about in proportion to N: keep ``lam * samples`` fixed when changing N (measured at 256²,
    docs/siren.md).
    ``stratified`` jitters each sample inside its interval (an unbiased integral estimate);
    ``lr_schedule="cosine"`` decays the learning rate to ``lr_final_fraction`` of its start.
    ``compile`` runs the loss through ``torch.compile`` (fuses the sine layers; falls back to eager
    execution when compilation fails, e.g. without a C++ compiler).
    """

    iterations: int = 4500
    lam: float = 5e-4
    batch_size: int = 512
    samples: int = 256
    learning_rate: float = 1e-4
    stratified: bool = False
    lr_schedule: LrSchedule = "constant"
    lr_final_fraction: float = 0.05
    seed: int = 0
    report_every: int = 10
    regulariser_eps: float = 1e-6
    # Extra lines per step, in uniformly random directions through uniformly random points of the
    # domain, that enter only the regulariser (0 = the paper's eq. 5 on the measured rays alone,
    # which acts along the few measured directions only). R is averaged over both sets of lines.
    regulariser_lines: int = 0
    # Exponent p of R_i = δ^(-p) Σ |Δf|^p: 0.5 is the paper's eq. 5 (robust, sparsity-promoting);
    # 1 is total variation along each ray, whose cost grows with contrast linearly, not as √.
    regulariser_power: float = 0.5
    compile: bool = False

    def __post_init__(self) -> None:
        for name in ("iterations", "batch_size", "samples", "report_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.regulariser_power <= 2.0:
            raise ValueError(f"regulariser_power must be in (0, 2], got {self.regulariser_power}")
        if self.regulariser_lines < 0:
            raise ValueError(f"regulariser_lines must be >= 0, got {self.regulariser_lines}")
        if self.samples < 2 and self.lam > 0:
            raise ValueError("the ray regulariser needs at least 2 samples per ray")
        if self.lam < 0 or self.learning_rate <= 0 or self.regulariser_eps <= 0:
            raise ValueError("lam must be >= 0, learning_rate and regulariser_eps > 0")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# The CPU preset (measured in benchmarks/bench_siren.py, docs/siren.md): fewer stratified samples,
# a 10x larger learning rate with cosine decay and larger batches cut the network evaluations;
# λ = 1e-4 beat 5e-4 and 0 in PSNR on the 512² fine-structure phantom (the paper's Fig. 4 agrees).
# Measured alternatives that did not beat it at 256² (docs/siren.md): N = 128 with B = 384 (equal
# points per step, λ scaled by 48/128), N = 24 with B = 2048, lr 3e-3 (diverges), ω = 45 or 60.
PRESETS: dict[str, FitSettings] = {
    "paper": FitSettings(),
    "fast": FitSettings(
        iterations=1500,
        lam=1e-4,
        batch_size=1024,
        samples=48,
        learning_rate=1e-3,
        stratified=True,
        lr_schedule="cosine",
        compile=True,
    ),
}


class ImplicitVolume:
    """The fitted attenuation function in world coordinates: f(x) = value_scale * f_Θ(x / length_scale).

    ``length_scale`` is the world length mapped to 1 (the largest half extent of the volume box,
    so the box lies in (-1, 1)^d); ``value_scale`` turns network outputs into attenuation per
    world unit.
    """

    def __init__(
        self, model: Siren, length_scale: float, value_scale: float, grid: VolumeGrid
    ) -> None:
        self.model = model
        self.length_scale = float(length_scale)
        self.value_scale = float(value_scale)
        self.grid = grid

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @torch.no_grad()
    def evaluate(self, points: np.ndarray | torch.Tensor, chunk: int = 65536) -> torch.Tensor:
        """Attenuation at world points (..., d) -> (...), float32 on the model's device."""
        pts = torch.as_tensor(points, dtype=torch.float32, device=self.device)
        flat = pts.reshape(-1, pts.shape[-1]) / self.length_scale
        out = torch.empty(flat.shape[0], dtype=torch.float32, device=self.device)
        was_training = self.model.training
        self.model.eval()
        for start in range(0, flat.shape[0], chunk):
            out[start : start + chunk] = self.model(flat[start : start + chunk])
        self.model.train(was_training)
        return (out * self.value_scale).reshape(pts.shape[:-1])

    def sample(
        self, grid: VolumeGrid | None = None, upsample: int = 1, supersample: int = 1
    ) -> np.ndarray:
        """The function at the voxel centres of ``grid`` (default: the reconstruction grid,
        ``upsample`` times finer per axis over the same extent), float32 (ny, nx) / (nz, ny, nx).

        ``supersample`` > 1 returns voxel means instead: the average of supersample^d points on a
        regular sub-grid of each voxel (the discretisation of an area-averaged ground truth).
        """
        if upsample < 1 or supersample < 1:
            raise ValueError(
                f"upsample and supersample must be >= 1, got {upsample}, {supersample}"
            )
        grid = grid or self.grid
        if upsample > 1:
            grid = grid.with_shape(tuple(n * upsample for n in grid.shape))
        if supersample > 1:
            fine = grid.with_shape(tuple(n * supersample for n in grid.shape))
            values = self.sample(fine)
            blocks: list[int] = []
            for n in grid.shape:
                blocks += [n, supersample]
            axes = tuple(range(1, 2 * grid.ndim, 2))
            return values.reshape(blocks).mean(axis=axes, dtype=np.float64).astype(np.float32)
        axes_world = [grid.x_centers(), grid.y_centers()]
        if grid.ndim == 3:
            axes_world.append(grid.z_centers())
        mesh = np.meshgrid(*axes_world[::-1], indexing="ij")  # array order (z,) y, x
        points = np.stack(mesh[::-1], axis=-1)  # world (x, y[, z]) per voxel
        return self.evaluate(points).cpu().numpy().astype(np.float32)

    def config(self) -> dict[str, Any]:
        """JSON-safe description sufficient to rebuild the function from its weights."""
        return {
            "network": self.model.config.to_dict(),
            "length_scale": self.length_scale,
            "value_scale": self.value_scale,
            "grid": {"shape": list(self.grid.shape), "voxel_size": list(self.grid.voxel_size)},
        }


@dataclass
class SirenResult:
    """The fitted function, per-report convergence records and timing."""

    function: ImplicitVolume
    convergence: list[dict[str, float]] = field(default_factory=list)
    iterations: int = 0
    seconds: float = 0.0
    stopped_early: bool = False

    @property
    def seconds_per_iteration(self) -> float:
        return self.seconds / max(1, self.iterations)


def ray_regulariser(
    values: torch.Tensor, delta: torch.Tensor, eps: float, power: float = 0.5
) -> torch.Tensor:
    """R_i = δ^(-p) Σ_k |f(x_{k+1}) - f(x_k)|^p per ray, shape (B,); p = 1/2 is eq. 5.

    (|Δ| + ε)^p - ε^p keeps the gradient finite at Δ = 0; rays that miss the box count 0.
    """
    diff = (values[:, 1:] - values[:, :-1]).abs()
    if power == 0.5:
        root = torch.sqrt(diff + eps) - math.sqrt(eps)
        scale = delta.clamp_min(1e-30).rsqrt()
    else:
        root = (diff + eps) ** power - eps**power
        scale = delta.clamp_min(1e-30) ** -power
    scale = torch.where(delta > 0, scale, torch.zeros_like(delta))
    return root.sum(dim=1) * scale


def project(
    model: Callable[[torch.Tensor], torch.Tensor], rays: RaySet, samples: int | torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mid-point line integrals p_i = Σ_k f(x_k) δ (eq. 3) of ``rays``; also f(x_k) (B, N) and δ.

    ``model`` maps normalised points (B, N, d) to values (B, N); ``samples`` is N (mid-points) or
    per-ray sample offsets in interval units (see ``sample_points``). Lengths are normalised.
    """
    points, delta = sample_points(rays, samples)
    values = model(points)
    return values.sum(dim=1) * delta, values, delta


def data_value_scale(data: np.ndarray) -> float:
    """c with data / c of order 1 (half the largest line integral; 1 for empty data)."""
    peak = float(np.max(np.abs(data))) if data.size else 0.0
    return peak / 2.0 if peak > 0 and math.isfinite(peak) else 1.0


def fit_siren(
    geometry: Geometry,
    data: np.ndarray | torch.Tensor,
    *,
    network: SirenConfig | None = None,
    settings: FitSettings | None = None,
    callback: Callback | None = None,
    device: str | torch.device = "cpu",
    rays: RaySet | None = None,
) -> SirenResult:
    """Fit f_Θ to line integrals ``data`` (shape ``geometry.data_shape``, world units) by minimising
    eq. 6, (1/B) Σ (p_i - p̂_i)² + (λ/B) Σ R_i, over mini-batches of B rays with Adam.

    Data are divided by c = max|p̂| / 2 and lengths by the domain scale s, so the network learns
    g = f s / c of order 1 on (-1, 1)^d; the returned function undoes both. ``callback`` gets an
    ``IterationState`` every iteration (True stops the fit early): every ``settings.report_every``
    iterations with the figures averaged since the last record (those go to the convergence
    record), in between with the step's own.
    """
    settings = settings or FitSettings()
    dev = resolve_device(device)
    data_np = np.asarray(
        data.detach().cpu().numpy() if isinstance(data, torch.Tensor) else data, dtype=np.float64
    )
    if data_np.shape != tuple(geometry.data_shape):
        raise ValueError(
            f"data shape {data_np.shape} does not match the geometry's {tuple(geometry.data_shape)}"
        )
    if not np.all(np.isfinite(data_np)):
        raise ValueError("data contain NaN or Inf")
    network = network or SirenConfig(in_features=geometry.volume.ndim)
    if network.in_features != geometry.volume.ndim:
        network = replace(network, in_features=geometry.volume.ndim)
    rays = rays if rays is not None else make_ray_set(geometry, dev)
    if rays.count != data_np.size:
        raise ValueError(f"{rays.count} rays but {data_np.size} measurements")

    length_scale = domain_scale(geometry.volume)
    half_extent = domain_half_extent(geometry.volume) / length_scale
    data_scale = data_value_scale(data_np)
    target = torch.as_tensor((data_np / data_scale).ravel(), dtype=torch.float32, device=dev)

    generator = torch.Generator(device="cpu").manual_seed(settings.seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(settings.seed)
        model = Siren(network).to(dev)
    function = ImplicitVolume(model, length_scale, data_scale / length_scale, geometry.volume)
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.learning_rate)
    schedule = _lr_factor(settings)
    sample_gen = generator if settings.stratified else None
    lam, eps, power = settings.lam, settings.regulariser_eps, settings.regulariser_power

    def eager_loss(
        origins: torch.Tensor,
        directions: torch.Tensor,
        t_near: torch.Tensor,
        t_far: torch.Tensor,
        offsets: torch.Tensor,
        measured: torch.Tensor,
        extra: tuple[torch.Tensor, ...] = (),
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        predicted, values, delta = project(
            model, RaySet(origins, directions, t_near, t_far), offsets
        )
        data_term = torch.mean((predicted - measured) ** 2)
        if lam > 0:
            per_ray = ray_regulariser(values, delta, eps, power)
            if extra:
                _, extra_values, extra_delta = project(model, RaySet(*extra[:4]), extra[4])
                extra_reg = ray_regulariser(extra_values, extra_delta, eps, power)
                per_ray = torch.cat([per_ray, extra_reg])
            reg = per_ray.mean()
            return data_term + lam * reg, data_term, reg
        return data_term, data_term, torch.zeros_like(data_term)

    step_loss: Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = eager_loss
    if settings.compile:
        step_loss = torch.compile(eager_loss, dynamic=False)
    batch = min(settings.batch_size, rays.count)

    records: list[dict[str, float]] = []
    totals = {"loss": 0.0, "data": 0.0, "regulariser": 0.0}
    order = torch.randperm(rays.count, generator=generator)
    cursor, window = 0, 0
    start = time.perf_counter()
    result = SirenResult(function)
    model.train()
    for it in range(1, settings.iterations + 1):
        # Rays are drawn without replacement within an epoch (paper: 4500 iterations = 150 epochs).
        if cursor + batch > rays.count:
            order, cursor = torch.randperm(rays.count, generator=generator), 0
        index = order[cursor : cursor + batch].to(dev)
        cursor += batch
        sub = rays.subset(index)
        offsets = _sample_offsets(batch, settings.samples, sample_gen, dev)
        extra: tuple[torch.Tensor, ...] = ()
        if lam > 0 and settings.regulariser_lines:
            lines = random_lines(settings.regulariser_lines, half_extent, generator, dev)
            extra = (
                *astuple_rays(lines),
                _sample_offsets(lines.count, settings.samples, generator, dev),
            )
        args = (sub.origins, sub.directions, sub.t_near, sub.t_far, offsets, target[index], extra)
        try:
            loss, data_term, reg = step_loss(*args)
        except Exception:  # noqa: BLE001 - a failed compilation falls back to eager execution
            if step_loss is eager_loss:
                raise
            step_loss = eager_loss
            loss, data_term, reg = step_loss(*args)
        for group in optimiser.param_groups:
            group["lr"] = settings.learning_rate * schedule(it)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

        step = {
            "loss": float(loss.detach()),
            "data": float(data_term.detach()),
            "regulariser": float(reg.detach()),
        }
        for key, value in step.items():
            totals[key] += value
        window += 1
        if it % settings.report_every and it != settings.iterations:
            # between records the callback still sees every step (this batch's figures), so a
            # cancellation lands within one iteration, not within report_every of them
            state = IterationState(
                iteration=it,
                iterations=settings.iterations,
                metrics=step | {"residual": math.sqrt(max(step["data"], 0.0))},
                estimate=function.sample,
                stage="siren",
            )
            if notify(callback, state):
                result.stopped_early, result.iterations = True, it
                break
            continue
        record: dict[str, float] = {"iteration": it} | {k: v / window for k, v in totals.items()}
        record["residual"] = math.sqrt(record["data"])
        record["objective"] = record["loss"]  # the contract's name for what is minimised
        record["seconds"] = time.perf_counter() - start
        records.append(record)
        totals = dict.fromkeys(totals, 0.0)
        window = 0
        state = IterationState(
            iteration=it,
            iterations=settings.iterations,
            metrics={k: v for k, v in record.items() if k != "iteration"},
            estimate=function.sample,
            stage="siren",
        )
        if notify(callback, state):
            result.stopped_early = it < settings.iterations
            result.iterations = it
            break
        result.iterations = it
    model.eval()
    result.seconds = time.perf_counter() - start
    result.convergence = records
    return result


def astuple_rays(rays: RaySet) -> tuple[torch.Tensor, ...]:
    return (rays.origins, rays.directions, rays.t_near, rays.t_far)


def random_lines(
    count: int, half_extent: np.ndarray, generator: torch.Generator, device: torch.device
) -> RaySet:
    """``count`` lines through uniform points of the box |x_j| <= half_extent_j in uniform
    directions, clipped to the box (normalised units)."""
    ndim = len(half_extent)
    half = torch.as_tensor(half_extent, dtype=torch.float64)
    points = (2.0 * torch.rand((count, ndim), generator=generator, dtype=torch.float64) - 1) * half
    directions = torch.randn((count, ndim), generator=generator, dtype=torch.float64)
    directions /= directions.norm(dim=1, keepdim=True).clamp_min(1e-12)
    o, d = points.numpy(), directions.numpy()
    o = o - np.sum(o * d, axis=-1, keepdims=True) * d
    t_near, t_far = clip_rays(o, d, np.asarray(half_extent, dtype=np.float64))

    def tensor(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32, device=device)

    return RaySet(tensor(o), tensor(d), tensor(t_near), tensor(t_far))


def _sample_offsets(
    rays: int, samples: int, generator: torch.Generator | None, device: torch.device
) -> torch.Tensor:
    """Sample positions in interval units, (rays, N): k + 1/2, or k + U(0, 1) when stratified."""
    k = torch.arange(samples, dtype=torch.float32)
    if generator is None:
        offsets = (k + 0.5).expand(rays, samples)
    else:
        offsets = k + torch.rand((rays, samples), generator=generator, dtype=torch.float32)
    return offsets.to(device)


def _lr_factor(settings: FitSettings) -> Callable[[int], float]:
    if settings.lr_schedule == "constant":
        return lambda _it: 1.0
    floor, n = settings.lr_final_fraction, settings.iterations

    def cosine(it: int) -> float:
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * (it - 1) / max(1, n - 1)))

    return cosine
