"""Response models of the API routes that are not the job report (lists, artifacts)."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel

from services.workers.job_report import JobPublic, JobSummaryPublic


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
    """A page of a job's artifacts (by key); `next` is the URL of the following page, None on
    the last."""

    items: list[ArtifactPublic]
    next: str | None = None


class JobPagePublic(JobPublic):
    """The job report with its stage rows and cost entries in pages (by row id): every row
    while there are no more than the limit, else the first page and the URL of the next.
    stage_summary and the cost totals always cover all rows."""

    stages_total: int
    stages_next: str | None = None
    cost_entries_total: int
    cost_entries_next: str | None = None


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
