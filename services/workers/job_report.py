"""The job report: what `GET /v1/jobs/{id}` returns and `dream run` prints -- stage shards, a
per-stage summary and the costs -- built from the records."""

from __future__ import annotations

import statistics
from datetime import datetime
from typing import Any

from pydantic import BaseModel

from services.core.costs import summarise_costs
from services.store.models import CostEntry, Job, StageRun, utcnow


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
    progress: float | None = None  # what the running shard last reported, in [0, 1]
    progress_message: str | None = None
    progress_at: datetime | None = None


class StageSummary(BaseModel):
    """One DAG node: its shards by state, what it waits for, the first failure's error and,
    while shards remain, an ETA in seconds (stage_eta_s)."""

    stage: str
    shards: int
    state: str
    counts: dict[str, int]
    after: list[str] = []
    error: str | None = None
    eta_s: float | None = None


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


def _shard_estimate_s(row: StageRun, now: datetime) -> float | None:
    """A running shard's whole wall time extrapolated from its progress (elapsed / fraction),
    None before it has reported enough (5 %) to extrapolate."""
    if row.started_at is None or not row.progress or row.progress < 0.05:
        return None
    return max((now - row.started_at).total_seconds(), 0.0) / row.progress


def stage_eta_s(rows: list[StageRun], shards: int, now: datetime) -> float | None:
    """Seconds until a stage's shards are done, one worker assumed: the shards not started x
    the median wall time of its finished shards, plus each running shard's share of that median
    not yet spent. Without a finished shard the median comes from the running shards' progress
    (elapsed / fraction). None when nothing is left or nothing gives a shard time yet."""
    finished = sorted(r.wall_s for r in rows if r.state == "succeeded" and r.wall_s is not None)
    running = [r for r in rows if r.state == "running"]
    waiting = max(shards - sum(1 for r in rows if r.state == "succeeded") - len(running), 0)
    if not running and not waiting:
        return None
    times = finished or sorted(t for r in running if (t := _shard_estimate_s(r, now)) is not None)
    if not times:
        return None
    median = statistics.median(times)
    left_running = 0.0
    for row in running:
        elapsed = (now - row.started_at).total_seconds() if row.started_at else 0.0
        if row.progress:
            left_running += median * (1.0 - row.progress)
        else:
            left_running += max(median - elapsed, 0.0)
    return waiting * median + left_running


def _stage_summaries(job: Job, rows: list[StageRun], now: datetime) -> list[StageSummary]:
    out = []
    for node in job.dag:
        counts: dict[str, int] = {}
        mine = [row for row in rows if row.stage == node["stage"]]
        for row in mine:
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
        failed = next((r for r in mine if r.state == "failed"), None)
        out.append(
            StageSummary(
                stage=node["stage"],
                shards=node["shards"],
                state=state,
                counts=counts,
                after=list(node.get("after", [])),
                error=failed.error if failed is not None else None,
                eta_s=stage_eta_s(mine, int(node["shards"]), now)
                if state in ("running", "queued")
                else None,
            )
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
        stage_summary=_stage_summaries(job, rows, utcnow()),
        stages=[StagePublic.model_validate(r, from_attributes=True) for r in rows],
        costs=CostsPublic(
            **summary, entries=[CostPublic.model_validate(c, from_attributes=True) for c in costs]
        ),
    )
