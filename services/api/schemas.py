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
