"""Response models of the API routes that are not the job report (lists, artifacts)."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel

from services.workers.job_report import JobSummaryPublic


class JobListPublic(BaseModel):
    items: list[JobSummaryPublic]
    total: int
    limit: int
    offset: int
    next_offset: int | None


class ArtifactPublic(BaseModel):
    key: str
    stage: str
    shard: int
    size: int
    sha256: str
    url: str
    expires_at: datetime


class ArtifactListPublic(BaseModel):
    items: list[ArtifactPublic]


class DatasetFilePublic(BaseModel):
    path: str
    size: int
    sha256: str
    url: str


class DatasetPublic(BaseModel):
    """Where a finished job's LeRobot dataset lives: its prefix in the object store, counts,
    and a presigned URL per file (valid until expires_at)."""

    job_id: str
    repo_id: str
    prefix: str
    episodes: int
    frames: int
    fps: int
    files: list[DatasetFilePublic]
    expires_at: datetime
