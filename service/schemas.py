"""Request and response models, split by role (create / public)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import AnyHttpUrl, BaseModel, ConfigDict, Field

from workers.jobs import JobState


class DatasetRegister(BaseModel):
    """Register a file already on an allowed shared root (no copy)."""

    model_config = ConfigDict(extra="forbid")
    path: str = Field(min_length=1, max_length=4096)
    geometry: dict[str, Any] | None = None


class DatasetPublic(BaseModel):
    id: str
    filename: str
    format: str
    shape: list[int]
    dtype: str
    size: int
    sha256: str
    geometry: dict[str, Any] | None
    registered: bool
    created: datetime
    warnings: list[str] = Field(
        default_factory=list,
        description="input that is valid but probably a mistake (e.g. radians without units)",
    )


class DatasetList(BaseModel):
    items: list[DatasetPublic]
    next_page_token: str | None = None


class AlgorithmPublic(BaseModel):
    name: str
    version: str
    summary: str
    input_kind: str
    queue: str
    slab_separable: bool
    geometry_types: list[str]
    params_schema: dict[str, Any]


class AlgorithmList(BaseModel):
    items: list[AlgorithmPublic]


class JobCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    dataset_id: str = Field(min_length=1, max_length=64)
    algorithm: str = Field(min_length=1, max_length=64)
    params: dict[str, Any] = {}
    geometry: dict[str, Any] | None = Field(
        default=None, description="geometry JSON overriding the dataset's"
    )
    queue: Literal["cpu", "gpu"] | None = Field(
        default=None, description="override the algorithm's queue (default: gpu when device=cuda)"
    )
    webhook_url: AnyHttpUrl | None = None


class Progress(BaseModel):
    fraction: float = 0.0
    stage: str = ""
    iteration: int | None = None
    iterations: int | None = None
    message: str = ""


class ArtifactLink(BaseModel):
    name: str
    href: str


class ArtifactPublic(BaseModel):
    name: str
    media_type: str
    size: int
    sha256: str
    href: str


class ArtifactList(BaseModel):
    items: list[ArtifactPublic]


class JobError(BaseModel):
    type: str
    message: str


class JobPublic(BaseModel):
    id: str
    state: JobState
    progress: Progress
    created: datetime
    started: datetime | None
    finished: datetime | None
    algorithm: str
    algorithm_version: str
    params: dict[str, Any]
    dataset_id: str | None
    queue: str
    attempts: int
    runs: int = Field(0, description="completed pipeline runs: 1 for a job that ran exactly once")
    artifacts: list[ArtifactLink]
    error: dict[str, Any] | None
    summary: dict[str, Any] | None
    slabs: int = 0
    expires: datetime | None = None


class JobList(BaseModel):
    items: list[JobPublic]
    next_page_token: str | None = None


class Health(BaseModel):
    status: str
    checks: dict[str, str] = {}
