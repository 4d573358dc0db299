"""Parameters and catalogue entry of the SIREN coordinate-network reconstruction (torch-free)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import ConfigDict, Field

from workers.params.base import AlgorithmEntry, AlgorithmParams

PresetName = Literal["fast", "paper"]


class SirenParams(AlgorithmParams):
    """SIREN f_Θ fitted to the rays with the ray regulariser (paper C eq. 6) by Adam.

    ``preset`` fills every optimisation field left unset: ``paper`` is paper C §3.1 (4500
    iterations, λ = 5e-4, B = 512 rays, N = 256 mid-point samples, Adam lr 1e-4); ``fast`` is the
    CPU preset (1500 iterations, λ = 1e-4, B = 1024, N = 48 stratified samples, lr 1e-3 with
    cosine decay, torch.compile). Without a preset: ``fast`` on the CPU, ``paper`` on CUDA.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    preset: PresetName | None = Field(
        None, description="fast (CPU default) or paper (CUDA default)"
    )
    iterations: Annotated[int, Field(ge=1, le=200_000)] | None = None
    lam: Annotated[float, Field(ge=0.0, le=10.0)] | None = Field(
        None,
        alias="lambda",
        description="weight of the ray regulariser (eq. 6); keep lambda*samples fixed across N",
    )
    batch_size: Annotated[int, Field(ge=1, le=262_144)] | None = Field(
        None, description="rays per iteration"
    )
    samples: Annotated[int, Field(ge=2, le=4096)] | None = Field(
        None, description="mid-point samples per ray (N)"
    )
    learning_rate: Annotated[float, Field(gt=0.0, le=1.0)] | None = None
    stratified: bool | None = Field(None, description="jitter samples inside their intervals")
    lr_schedule: Literal["constant", "cosine"] | None = None
    compile: bool | None = Field(None, description="torch.compile the loss (falls back to eager)")
    regulariser_lines: Annotated[int, Field(ge=0, le=262_144)] | None = Field(
        None,
        description="extra random-direction lines per iteration in the regulariser only "
        "(0: the paper's eq. 5 on the measured rays alone)",
    )
    regulariser_power: Annotated[float, Field(gt=0.0, le=2.0)] | None = Field(
        None,
        description="exponent p of R_i = delta^-p sum |df|^p (0.5: the paper's eq. 5; "
        "1: total variation along each ray)",
    )
    omega: Annotated[float, Field(gt=0.0, le=1000.0)] = 30.0
    width: Annotated[int, Field(ge=4, le=2048)] = 128
    depth: Annotated[int, Field(ge=0, le=16, description="hidden width x width layers")] = 3
    upsample: Annotated[int, Field(ge=1, le=8, description="volume.h5 grid refinement")] = 1
    supersample: Annotated[int, Field(ge=1, le=8)] = Field(
        1, description="store voxel means of supersample^d points instead of centre values"
    )
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 0

    def iterations_to_run(self, angles: int | None = None) -> int:
        """The iterations the fit will take, preset included (for the service's limit)."""
        if self.iterations is not None:
            return self.iterations
        return PRESET_ITERATIONS[self.preset or ("paper" if self.device == "cuda" else "fast")]


# algorithms.inr.fit.PRESETS' iterations, here without importing torch (a test keeps them equal)
PRESET_ITERATIONS = {"paper": 4500, "fast": 1500}


ENTRIES = [
    AlgorithmEntry(
        name="siren",
        version="1.1.0",
        summary="Coordinate-network (SIREN) reconstruction with the ray regulariser",
        params=SirenParams,
        pipeline="workers.pipelines.siren:run",
        queue="cpu",
        takes_rows=True,
    ),
]
