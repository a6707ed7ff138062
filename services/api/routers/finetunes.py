"""/v1/finetunes (fine-tune runs on published datasets: create, inspect, list, cancel) and
/v1/finetune-schedules (cron, interval or new-demonstration triggers that make such runs)."""

from __future__ import annotations

import logging
from datetime import UTC, datetime, timedelta
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, status
from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.api.deps import RuntimeDep, TenantDep
from services.store import repo
from services.store.models import FinetuneEvaluation, FinetuneRun, FinetuneSchedule, utcnow
from services.training import TrainSpec
from services.training.schedule import Trigger, next_slot
from services.workers.evaluation import (
    enqueue_evaluation,
    report_key,
    start_evaluation,
    video_key,
)
from services.workers.finetune import enqueue_finetune, select_datasets

log = logging.getLogger(__name__)
router = APIRouter(tags=["finetunes"])


class Selector(BaseModel):
    """Which published datasets to train on: job ids, or jobs carrying all these labels, or
    every dataset published since the previous run (of this schedule; for a one-off run, of
    this tenant), optionally narrowed by labels."""

    model_config = ConfigDict(extra="forbid")
    jobs: list[Annotated[str, Field(max_length=32)]] | None = Field(default=None, max_length=500)
    labels: list[Annotated[str, Field(max_length=64)]] | None = Field(default=None, max_length=32)
    since_last_run: bool = False

    @model_validator(mode="after")
    def _one_kind(self):
        if self.jobs is not None and (self.labels or self.since_last_run):
            raise ValueError("selector: jobs cannot be combined with labels or since_last_run")
        if not self.jobs and not self.labels and not self.since_last_run:
            raise ValueError("selector needs jobs, labels or since_last_run")
        return self


class EvaluationCreate(BaseModel):
    """Closed-loop rollouts of a checkpoint in a job's twin from `episodes` held-out layouts
    (seeded by `seed`), `episodes_per_shard` per task on the render queue."""

    model_config = ConfigDict(extra="forbid")
    episodes: int = Field(default=10, ge=0, le=10_000, description="0: none (in a template)")
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    max_steps: int | None = Field(
        default=None, ge=1, le=100_000, description="control steps; default the demos' mean"
    )
    episodes_per_shard: int = Field(default=5, ge=1, le=1000)
    step: int | None = Field(default=None, ge=0, description="checkpoint step; default the last")
    job_id: str | None = Field(
        default=None, max_length=32, description="whose twin; default the run's first dataset"
    )
    device: Literal["auto", "cpu", "cuda"] = "auto"


class FinetuneCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    selector: Selector
    policy: str = "act"
    steps: int = Field(default=2000, ge=1, le=10_000_000)
    batch_size: int = Field(default=8, ge=1, le=4096)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    save_freq: int = Field(default=500, ge=1, description="checkpoint every this many steps")
    policy_options: dict[str, Any] = Field(
        default_factory=dict, description="lerobot policy fields (--policy.NAME=VALUE)"
    )
    evaluate: EvaluationCreate | None = Field(
        default=None,
        description="evaluate the last checkpoint when the run succeeds (a schedule's runs: "
        "10 episodes, seed 0 unless given; episodes 0: none)",
    )

    def spec(self) -> TrainSpec:
        """Validated by the trainer's own rules (InvalidInput -> 422)."""
        return TrainSpec(
            policy=self.policy,
            steps=self.steps,
            batch_size=self.batch_size,
            seed=self.seed,
            device=self.device,
            save_freq=self.save_freq,
            policy_options=self.policy_options,
        )


class CheckpointFilePublic(BaseModel):
    path: str
    size: int
    sha256: str
    url: str


class CheckpointPublic(BaseModel):
    step: int
    prefix: str
    files: list[CheckpointFilePublic]


class FinetunePublic(BaseModel):
    id: str
    status: str
    schedule_id: str | None
    request: dict[str, Any]
    dataset_job_ids: list[str]
    attempts: int
    device: str | None
    cancel_requested: bool
    metrics: list[dict[str, Any]]
    checkpoints: list[CheckpointPublic]
    machine_s: float
    gpu_s: float
    error: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    expires_at: datetime | None = None


class FinetuneListPublic(BaseModel):
    items: list[FinetunePublic]
    total: int
    limit: int
    offset: int
    next_offset: int | None


class ScheduleCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cron: str | None = Field(default=None, max_length=256)
    every_s: int | None = Field(default=None, ge=1, le=366 * 24 * 3600)
    on_new_demos: int | None = Field(default=None, ge=1, le=10_000_000)
    template: FinetuneCreate
    enabled: bool = True


class FiringPublic(BaseModel):
    slot: datetime
    fired_at: datetime
    run_id: str | None
    skipped: str | None


class SchedulePublic(BaseModel):
    id: str
    cron: str | None
    every_s: int | None
    on_new_demos: int | None
    template: dict[str, Any]
    enabled: bool
    created_at: datetime
    next_fire_at: datetime | None
    last_fired_at: datetime | None
    last_slot: datetime | None
    firings: list[FiringPublic]


def _run_public(rt, run: FinetuneRun, *, with_urls: bool) -> FinetunePublic:
    expiry = rt.settings.presign_expiry_s
    checkpoints = [
        CheckpointPublic(
            step=c["step"],
            prefix=c["prefix"],
            files=[
                CheckpointFilePublic(
                    **f, url=rt.store.presigned_url(c["prefix"] + f["path"], expiry)
                    if with_urls
                    else ""
                )
                for f in c["files"]
            ],
        )
        for c in (run.checkpoints or [])
    ]
    return FinetunePublic(
        id=run.id,
        status=run.status,
        schedule_id=run.schedule_id,
        request=run.request,
        dataset_job_ids=list(run.dataset_job_ids or []),
        attempts=run.attempts,
        device=run.device,
        cancel_requested=run.cancel_requested,
        metrics=list(run.metrics or []) if with_urls else list(run.metrics or [])[-1:],
        checkpoints=checkpoints,
        machine_s=run.machine_s or 0.0,
        gpu_s=run.gpu_s or 0.0,
        error=run.error,
        created_at=run.created_at,
        started_at=run.started_at,
        finished_at=run.finished_at,
        expires_at=datetime.now(UTC) + timedelta(seconds=expiry) if with_urls else None,
    )


def _own_run(session, tenant_id: str, run_id: str) -> FinetuneRun:
    run = repo.get_finetune_run(session, tenant_id=tenant_id, run_id=run_id)
    if run is None:  # another tenant's run is indistinguishable from a missing one
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"fine-tune run {run_id} not found")
    return run


def _load_run(rt, tenant_id: str, run_id: str) -> FinetunePublic:
    with rt.session() as s:
        return _run_public(rt, _own_run(s, tenant_id, run_id), with_urls=True)


@router.post(
    "/v1/finetunes",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=FinetunePublic,
    responses={422: {"description": "invalid request, no matching or incompatible datasets"}},
)
def create_finetune(body: FinetuneCreate, tenant: TenantDep, rt: RuntimeDep) -> FinetunePublic:
    body.spec()
    with rt.session() as s:
        previous, _ = repo.list_finetune_runs(s, tenant_id=tenant.id, limit=1, offset=0)
        found = select_datasets(
            s,
            rt.store,
            tenant_id=tenant.id,
            selector=body.selector.model_dump(exclude_none=True),
            since=previous[0].created_at if previous else None,
        )
        run = repo.create_finetune_run(
            s,
            tenant_id=tenant.id,
            request=body.model_dump(mode="json", exclude_none=True),
            dataset_job_ids=[d.job_id for d in found],
        )
        run_id = run.id
    try:
        enqueue_finetune(run_id)
    except Exception as exc:  # queued in the database: the schedules sweep resends it
        log.warning("enqueue of fine-tune run %s failed, the sweep will resend: %s", run_id, exc)
    return _load_run(rt, tenant.id, run_id)


@router.get("/v1/finetunes", response_model=FinetuneListPublic)
def list_finetunes(
    tenant: TenantDep,
    rt: RuntimeDep,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> FinetuneListPublic:
    with rt.session() as s:
        runs, total = repo.list_finetune_runs(s, tenant_id=tenant.id, limit=limit, offset=offset)
        items = [_run_public(rt, r, with_urls=False) for r in runs]
    next_offset = offset + limit if offset + limit < total else None
    return FinetuneListPublic(
        items=items, total=total, limit=limit, offset=offset, next_offset=next_offset
    )


@router.get("/v1/finetunes/{run_id}", response_model=FinetunePublic)
def get_finetune(run_id: str, tenant: TenantDep, rt: RuntimeDep) -> FinetunePublic:
    return _load_run(rt, tenant.id, run_id)


@router.post("/v1/finetunes/{run_id}/cancel", response_model=FinetunePublic)
def cancel_finetune(run_id: str, tenant: TenantDep, rt: RuntimeDep) -> FinetunePublic:
    """A queued run is cancelled at once; a running one when its worker sees the request
    (within a second: it stops the trainer process)."""
    with rt.session() as s:
        run = _own_run(s, tenant.id, run_id)
        if run.status in repo.FINETUNE_FINAL:
            raise HTTPException(status.HTTP_409_CONFLICT, f"run is {run.status} already")
        run.cancel_requested = True
        if run.status == "queued":
            run.status, run.finished_at = "cancelled", utcnow()
    return _load_run(rt, tenant.id, run_id)


def _schedule_public(session, schedule: FinetuneSchedule) -> SchedulePublic:
    firings = [
        FiringPublic(slot=f.slot, fired_at=f.fired_at, run_id=f.run_id, skipped=f.skipped)
        for f in repo.list_firings(session, schedule_id=schedule.id, limit=20)
    ]
    return SchedulePublic(
        id=schedule.id,
        cron=schedule.cron,
        every_s=schedule.every_s,
        on_new_demos=schedule.on_new_demos,
        template=schedule.template,
        enabled=schedule.enabled,
        created_at=schedule.created_at,
        next_fire_at=schedule.next_fire_at,
        last_fired_at=schedule.last_fired_at,
        last_slot=schedule.last_slot,
        firings=firings,
    )


@router.post(
    "/v1/finetune-schedules",
    status_code=status.HTTP_201_CREATED,
    response_model=SchedulePublic,
    responses={422: {"description": "invalid trigger (the cron parser's message) or template"}},
)
def create_schedule(body: ScheduleCreate, tenant: TenantDep, rt: RuntimeDep) -> SchedulePublic:
    trigger = Trigger(cron=body.cron, every_s=body.every_s, on_new_demos=body.on_new_demos)
    body.template.spec()
    anchor = utcnow().replace(microsecond=0)
    with rt.session() as s:
        schedule = repo.create_finetune_schedule(
            s,
            tenant_id=tenant.id,
            template=body.template.model_dump(mode="json", exclude_none=True),
            cron=body.cron,
            every_s=body.every_s,
            on_new_demos=body.on_new_demos,
            enabled=body.enabled,
            anchor_at=anchor,
            next_fire_at=next_slot(trigger, anchor, anchor),
        )
        return _schedule_public(s, schedule)


@router.get("/v1/finetune-schedules", response_model=list[SchedulePublic])
def list_schedules(tenant: TenantDep, rt: RuntimeDep) -> list[SchedulePublic]:
    with rt.session() as s:
        schedules = repo.list_finetune_schedules(s, tenant_id=tenant.id)
        return [_schedule_public(s, x) for x in schedules]


@router.get("/v1/finetune-schedules/{schedule_id}", response_model=SchedulePublic)
def get_schedule(schedule_id: str, tenant: TenantDep, rt: RuntimeDep) -> SchedulePublic:
    with rt.session() as s:
        schedule = repo.get_finetune_schedule(s, tenant_id=tenant.id, schedule_id=schedule_id)
        if schedule is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"schedule {schedule_id} not found")
        return _schedule_public(s, schedule)


class EvaluationShardPublic(BaseModel):
    shard: int
    first_episode: int
    episodes: int
    status: str
    attempts: int
    error: str | None


class EvaluationVideoPublic(BaseModel):
    episode: int
    success: bool
    key: str
    url: str


class EvaluationPublic(BaseModel):
    id: str
    run_id: str
    job_id: str
    checkpoint_step: int
    status: str
    request: dict[str, Any]
    shards: list[EvaluationShardPublic]
    report: dict[str, Any] | None
    report_url: str | None
    videos: list[EvaluationVideoPublic]
    machine_s: float
    gpu_s: float
    costs: list[dict[str, Any]]
    error: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    expires_at: datetime | None = None


def _evaluation_public(session, rt, ev: FinetuneEvaluation, *, with_urls: bool) -> EvaluationPublic:
    expiry = rt.settings.presign_expiry_s
    shards = repo.list_evaluation_shards(session, evaluation_id=ev.id)
    episodes = sorted(
        (e for r in shards if r.result for e in r.result["per_episode"] if e.get("video")),
        key=lambda e: e["index"],
    )
    url = (lambda key: rt.store.presigned_url(key, expiry)) if with_urls else (lambda key: "")
    return EvaluationPublic(
        id=ev.id,
        run_id=ev.run_id,
        job_id=ev.job_id,
        checkpoint_step=ev.checkpoint_step,
        status=ev.status,
        request=ev.request,
        shards=[
            EvaluationShardPublic(
                shard=r.shard,
                first_episode=r.first_episode,
                episodes=r.episodes,
                status=r.status,
                attempts=r.attempts,
                error=r.error,
            )
            for r in shards
        ],
        report=ev.report,
        report_url=url(report_key(ev)) if ev.report is not None else None,
        videos=[
            EvaluationVideoPublic(
                episode=e["index"],
                success=e["success"],
                key=video_key(ev, e["index"]),
                url=url(video_key(ev, e["index"])),
            )
            for e in episodes
        ],
        machine_s=ev.machine_s or 0.0,
        gpu_s=ev.gpu_s or 0.0,
        costs=list(ev.costs or []),
        error=ev.error,
        created_at=ev.created_at,
        started_at=ev.started_at,
        finished_at=ev.finished_at,
        expires_at=datetime.now(UTC) + timedelta(seconds=expiry) if with_urls else None,
    )


def _load_evaluation(rt, tenant_id: str, run_id: str, evaluation_id: str) -> EvaluationPublic:
    with rt.session() as s:
        ev = repo.get_finetune_evaluation(
            s, tenant_id=tenant_id, run_id=run_id, evaluation_id=evaluation_id
        )
        if ev is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"evaluation {evaluation_id} not found")
        return _evaluation_public(s, rt, ev, with_urls=True)


@router.post(
    "/v1/finetunes/{run_id}/evaluations",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=EvaluationPublic,
    responses={422: {"description": "no such checkpoint, or no twin (job) to evaluate in"}},
)
def create_evaluation(
    run_id: str, tenant: TenantDep, rt: RuntimeDep, body: EvaluationCreate | None = None
) -> EvaluationPublic:
    """Closed-loop evaluation of one of the run's checkpoints in a job's twin, sharded over the
    render pool; a checkpoint whose input features are not the job's fails naming both. No
    body: every default."""
    body = body or EvaluationCreate()
    with rt.session() as s:
        run = _own_run(s, tenant.id, run_id)
        ev = start_evaluation(s, run=run, request=body.model_dump(mode="json", exclude_none=True))
        evaluation_id, shards = ev.id, ev.shards
    enqueue_evaluation(evaluation_id, shards)
    return _load_evaluation(rt, tenant.id, run_id, evaluation_id)


@router.get("/v1/finetunes/{run_id}/evaluations", response_model=list[EvaluationPublic])
def list_evaluations(run_id: str, tenant: TenantDep, rt: RuntimeDep) -> list[EvaluationPublic]:
    with rt.session() as s:
        _own_run(s, tenant.id, run_id)
        return [
            _evaluation_public(s, rt, ev, with_urls=False)
            for ev in repo.list_finetune_evaluations(s, run_id=run_id)
        ]


@router.get("/v1/finetunes/{run_id}/evaluations/{evaluation_id}", response_model=EvaluationPublic)
def get_evaluation(
    run_id: str, evaluation_id: str, tenant: TenantDep, rt: RuntimeDep
) -> EvaluationPublic:
    return _load_evaluation(rt, tenant.id, run_id, evaluation_id)
