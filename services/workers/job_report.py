"""The job report: what `GET /v1/jobs/{id}` returns and `dream run` prints -- stage shards, a
per-stage summary and the costs -- built from the records."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel

from services.core.costs import summarise_costs
from services.store.models import CostEntry, Job, StageRun


class StagePublic(BaseModel):
    stage: str
    shard: int
    queue: str
    state: str
    attempts: int
    deliveries: int
    worker_id: str | None
    started_at: datetime | None
    finished_at: datetime | None
    wall_s: float | None
    cpu_s: float | None
    error: str | None
    metrics: dict[str, Any]


class StageSummary(BaseModel):
    stage: str
    shards: int
    state: str
    counts: dict[str, int]


class CostPublic(BaseModel):
    kind: str
    category: str
    source: str
    seconds: float
    stage: str
    shard: int
    attempt: int
    worker_kind: str


class CostsPublic(BaseModel):
    human_seconds: float
    human_by_category: dict[str, float]
    machine_wall_seconds: float
    machine_cpu_seconds: float
    entries: list[CostPublic]


class UploadPublic(BaseModel):
    filename: str
    size: int
    sha256: str
    probe: dict[str, Any]


class JobSummaryPublic(BaseModel):
    id: str
    status: str
    instruction: str
    error: str | None
    created_at: datetime
    updated_at: datetime
    finished_at: datetime | None


class JobPublic(JobSummaryPublic):
    upload: UploadPublic
    task_spec: dict[str, Any] | None = None  # goals, translator, rubric stages, spec_key
    stage_summary: list[StageSummary]
    stages: list[StagePublic]
    costs: CostsPublic


def _stage_summaries(job: Job, rows: list[StageRun]) -> list[StageSummary]:
    out = []
    for node in job.dag:
        counts: dict[str, int] = {}
        for row in rows:
            if row.stage == node["stage"]:
                counts[row.state] = counts.get(row.state, 0) + 1
        if counts.get("failed"):
            state = "failed"
        elif counts.get("succeeded", 0) == node["shards"]:
            state = "succeeded"
        elif counts.get("running"):
            state = "running"
        elif counts.get("queued"):
            state = "queued"
        elif counts.get("cancelled"):
            state = "cancelled"
        else:
            state = "pending"
        out.append(
            StageSummary(stage=node["stage"], shards=node["shards"], state=state, counts=counts)
        )
    return out


def job_summary(job: Job) -> JobSummaryPublic:
    return JobSummaryPublic(
        id=job.id,
        status=job.status,
        instruction=job.instruction,
        error=job.error,
        created_at=job.created_at,
        updated_at=job.updated_at,
        finished_at=job.finished_at,
    )


def job_public(job: Job, costs: list[CostEntry]) -> JobPublic:
    rows = list(job.stages)
    summary = summarise_costs(costs)
    return JobPublic(
        **job_summary(job).model_dump(),
        upload=UploadPublic(
            filename=job.upload_filename,
            size=job.upload_size,
            sha256=job.upload_sha256,
            probe=job.video_probe,
        ),
        task_spec=next(
            (r.metrics for r in rows if r.stage == "taskspec" and r.state == "succeeded"), None
        ),
        stage_summary=_stage_summaries(job, rows),
        stages=[StagePublic.model_validate(r, from_attributes=True) for r in rows],
        costs=CostsPublic(
            **summary, entries=[CostPublic.model_validate(c, from_attributes=True) for c in costs]
        ),
    )
