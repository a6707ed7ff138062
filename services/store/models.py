"""SQLAlchemy 2 models of every record the service keeps. The same models (and migrations) run
on Postgres (distributed) and SQLite (embedded)."""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


def new_id() -> str:
    return uuid.uuid4().hex


class UTCDateTime(TypeDecorator):
    """Timezone-aware timestamps on both backends (SQLite drops the zone; UTC is put back)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if isinstance(value, datetime) and value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column")
        return value

    def process_result_value(self, value, dialect):
        if isinstance(value, datetime) and value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        return value


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map = {datetime: UTCDateTime(), dict[str, Any]: JSON, list[Any]: JSON}


class Tenant(Base):
    __tablename__ = "tenants"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class TenantLimit(Base):
    """A tenant's overrides of the default limits (settings DREAM_TENANT_MAX_...); a NULL
    column means the default (see services/core/quotas.py TenantLimits)."""

    __tablename__ = "tenant_limits"

    tenant_id: Mapped[str] = mapped_column(
        ForeignKey("tenants.id", ondelete="CASCADE"), primary_key=True
    )
    demos_per_job: Mapped[int | None] = mapped_column(Integer, default=None)
    shards_per_job: Mapped[int | None] = mapped_column(Integer, default=None)
    running_jobs: Mapped[int | None] = mapped_column(Integer, default=None)
    queued_shards: Mapped[int | None] = mapped_column(Integer, default=None)
    machine_s_per_day: Mapped[float | None] = mapped_column(Float, default=None)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class ApiKey(Base):
    """Only the SHA-256 of a key is stored; the key itself is shown once at creation."""

    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    prefix: Mapped[str] = mapped_column(String(16))
    label: Mapped[str] = mapped_column(String(128), default="")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(default=None)


def _manifest_labels(context) -> list[str]:
    manifest = context.get_current_parameters().get("manifest") or {}
    return list(manifest.get("labels") or []) if isinstance(manifest, dict) else []


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (Index("ix_jobs_tenant_created", "tenant_id", "created_at"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"))
    status: Mapped[str] = mapped_column(String(16), index=True)
    instruction: Mapped[str] = mapped_column(Text)
    manifest: Mapped[dict[str, Any]] = mapped_column()
    dag: Mapped[list[Any]] = mapped_column()
    upload_key: Mapped[str] = mapped_column(String(512))
    upload_filename: Mapped[str] = mapped_column(String(256), default="")
    upload_size: Mapped[int] = mapped_column(BigInteger)
    upload_sha256: Mapped[str] = mapped_column(String(64))
    video_probe: Mapped[dict[str, Any]] = mapped_column(default=dict)
    # The manifest's `labels` (fine-tune selectors match them), copied at insert.
    labels: Mapped[list[Any]] = mapped_column(default=_manifest_labels)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)

    stages: Mapped[list[StageRun]] = relationship(
        back_populates="job", cascade="all, delete-orphan", order_by="StageRun.id"
    )


class StageRun(Base):
    """One row per stage shard. `attempts` counts runs started; `deliveries` counts claims
    (a poison shard that kills its worker raises deliveries until it is FAILED)."""

    __tablename__ = "stages"
    __table_args__ = (
        UniqueConstraint("job_id", "stage", "shard", name="uq_stages_job_stage_shard"),
        Index("ix_stages_state_lease", "state", "lease_expires_at"),
        Index("ix_stages_queue_state", "queue", "state"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    stage: Mapped[str] = mapped_column(String(64))
    shard: Mapped[int] = mapped_column(Integer)
    queue: Mapped[str] = mapped_column(String(32))
    state: Mapped[str] = mapped_column(String(16))
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    deliveries: Mapped[int] = mapped_column(Integer, default=0)
    transient_retries: Mapped[int] = mapped_column(Integer, default=0)
    worker_id: Mapped[str | None] = mapped_column(String(256), default=None)
    lease_expires_at: Mapped[datetime | None] = mapped_column(default=None)
    enqueued_at: Mapped[datetime | None] = mapped_column(default=None)
    # When its inputs were complete; a PENDING row with ready_at set is held back by the
    # per-tenant fairness cap (max_inflight_shards) and released in ready_at order.
    ready_at: Mapped[datetime | None] = mapped_column(default=None)
    started_at: Mapped[datetime | None] = mapped_column(default=None)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)
    wall_s: Mapped[float | None] = mapped_column(Float, default=None)
    cpu_s: Mapped[float | None] = mapped_column(Float, default=None)
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    # What the running stage last reported (ctx.progress), written while it runs: a fraction
    # in [0, 1], its message and when it was reported.
    progress: Mapped[float | None] = mapped_column(Float, default=None)
    progress_message: Mapped[str | None] = mapped_column(Text, default=None)
    progress_at: Mapped[datetime | None] = mapped_column(default=None)

    job: Mapped[Job] = relationship(back_populates="stages")


class Artifact(Base):
    __tablename__ = "artifacts"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    stage: Mapped[str] = mapped_column(String(64))
    shard: Mapped[int] = mapped_column(Integer)
    key: Mapped[str] = mapped_column(String(1024), unique=True)
    size: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class CostEntry(Base):
    """Human (declared or measured) and machine (measured per shard attempt) time."""

    __tablename__ = "cost_entries"
    __table_args__ = (
        UniqueConstraint(
            "job_id", "kind", "category", "stage", "shard", "attempt", name="uq_cost_entries_entry"
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(16))  # human | machine
    category: Mapped[str] = mapped_column(String(64))
    source: Mapped[str] = mapped_column(String(16))  # measured | declared
    seconds: Mapped[float] = mapped_column(Float)
    stage: Mapped[str] = mapped_column(String(64), default="")
    shard: Mapped[int] = mapped_column(Integer, default=-1)
    attempt: Mapped[int] = mapped_column(Integer, default=0)
    worker_kind: Mapped[str] = mapped_column(String(32), default="")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class IdempotencyKey(Base):
    __tablename__ = "idempotency_keys"

    tenant_id: Mapped[str] = mapped_column(
        ForeignKey("tenants.id", ondelete="CASCADE"), primary_key=True
    )
    key: Mapped[str] = mapped_column(String(256), primary_key=True)
    request_sha256: Mapped[str] = mapped_column(String(64))
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class WebhookEndpoint(Base):
    """A tenant's callback URL and the events it receives. `secret` (whsec_...) signs every
    delivery; it is returned once at creation, never logged or listed, and stored sealed with
    DREAM_SECRETS_KEY (services/core/secretbox.py; a plaintext from before is sealed when read)."""

    __tablename__ = "webhook_endpoints"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    url: Mapped[str] = mapped_column(String(2048))
    events: Mapped[list[Any]] = mapped_column()
    secret: Mapped[str] = mapped_column(String(128))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    disabled_at: Mapped[datetime | None] = mapped_column(default=None)


class WebhookDelivery(Base):
    """The outbox: one row per (endpoint, event), written in the transaction that caused the
    event, sent by the workers' delivery loop; `attempts_log` keeps every try."""

    __tablename__ = "webhook_deliveries"
    __table_args__ = (
        Index("ix_webhook_deliveries_status_next", "status", "next_attempt_at"),
        Index("ix_webhook_deliveries_endpoint_created", "endpoint_id", "created_at"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    endpoint_id: Mapped[str] = mapped_column(
        ForeignKey("webhook_endpoints.id", ondelete="CASCADE")
    )
    event_id: Mapped[str] = mapped_column(String(64))
    event_type: Mapped[str] = mapped_column(String(64))
    payload: Mapped[dict[str, Any]] = mapped_column()
    status: Mapped[str] = mapped_column(String(16))  # pending | sending | succeeded | failed
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    next_attempt_at: Mapped[datetime | None] = mapped_column(default=None)
    last_status_code: Mapped[int | None] = mapped_column(Integer, default=None)
    last_error: Mapped[str | None] = mapped_column(Text, default=None)
    attempts_log: Mapped[list[Any]] = mapped_column(default=list)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)


class Upload(Base):
    """A tenant's content-addressed upload: a capture video or a deployment-camera still
    (PNG/JPEG), stored once per (tenant, sha256) under `key` and shared by the jobs made from
    it; each job keeps its own copy of its stills (see submission.still_key)."""

    __tablename__ = "uploads"
    __table_args__ = (UniqueConstraint("tenant_id", "sha256", name="uq_uploads_tenant_sha256"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"))
    sha256: Mapped[str] = mapped_column(String(64))
    size: Mapped[int] = mapped_column(BigInteger)
    kind: Mapped[str] = mapped_column(String(16))  # video | image
    filename: Mapped[str] = mapped_column(String(256), default="")
    key: Mapped[str] = mapped_column(String(1024))
    probe: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Batch(Base):
    """One `POST /v1/batches` request: its lines' results are BatchLine rows."""

    __tablename__ = "batches"
    __table_args__ = (Index("ix_batches_tenant_created", "tenant_id", "created_at"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"))
    line_count: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class BatchLine(Base):
    """The result of one line of a batch: its HTTP-like status, the job it created or replayed
    (written in the job's own transaction), or the {path, message} errors that refused it."""

    __tablename__ = "batch_lines"

    batch_id: Mapped[str] = mapped_column(
        ForeignKey("batches.id", ondelete="CASCADE"), primary_key=True
    )
    line: Mapped[int] = mapped_column(Integer, primary_key=True)
    status: Mapped[int] = mapped_column(Integer)
    job_id: Mapped[str | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="CASCADE"), index=True, default=None
    )
    replayed: Mapped[bool] = mapped_column(Boolean, default=False)
    errors: Mapped[list[Any]] = mapped_column(default=list)


class FinetuneRun(Base):
    """One fine-tune run: its request, the jobs whose datasets it trains on, the metrics the
    trainer logged (one {step, loss, lr, ...} per logged step), the checkpoints uploaded so far
    (finetunes/{tenant}/{run}/checkpoints/{step}/), its lease and its machine time."""

    __tablename__ = "finetune_runs"
    __table_args__ = (
        Index("ix_finetune_runs_tenant_created", "tenant_id", "created_at"),
        Index("ix_finetune_runs_status_lease", "status", "lease_expires_at"),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"))
    schedule_id: Mapped[str | None] = mapped_column(
        ForeignKey("finetune_schedules.id", ondelete="SET NULL"), index=True, default=None
    )
    status: Mapped[str] = mapped_column(String(16))  # queued|running|succeeded|failed|cancelled
    request: Mapped[dict[str, Any]] = mapped_column()
    dataset_job_ids: Mapped[list[Any]] = mapped_column(default=list)
    metrics: Mapped[list[Any]] = mapped_column(default=list)
    checkpoints: Mapped[list[Any]] = mapped_column(default=list)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    worker_id: Mapped[str | None] = mapped_column(String(256), default=None)
    lease_expires_at: Mapped[datetime | None] = mapped_column(default=None)
    device: Mapped[str | None] = mapped_column(String(16), default=None)
    machine_s: Mapped[float] = mapped_column(Float, default=0.0)
    gpu_s: Mapped[float] = mapped_column(Float, default=0.0)
    costs: Mapped[list[Any]] = mapped_column(default=list)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(default=None)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)


class FinetuneSchedule(Base):
    """A tenant's recurring fine-tune: a cron expression, a plain interval (every_s, slots at
    anchor_at + k * every_s) or an event trigger (on_new_demos), and the run request it makes."""

    __tablename__ = "finetune_schedules"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"), index=True)
    cron: Mapped[str | None] = mapped_column(String(256), default=None)
    every_s: Mapped[int | None] = mapped_column(Integer, default=None)
    on_new_demos: Mapped[int | None] = mapped_column(Integer, default=None)
    template: Mapped[dict[str, Any]] = mapped_column()
    enabled: Mapped[bool] = mapped_column(Boolean, default=True)
    anchor_at: Mapped[datetime] = mapped_column(default=utcnow)
    next_fire_at: Mapped[datetime | None] = mapped_column(default=None, index=True)
    last_fired_at: Mapped[datetime | None] = mapped_column(default=None)
    last_slot: Mapped[datetime | None] = mapped_column(default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class FinetuneFiring(Base):
    """One firing of a schedule for one slot; the unique (schedule, slot) row is what makes
    firing exactly once when several beat processes run."""

    __tablename__ = "finetune_firings"
    __table_args__ = (
        UniqueConstraint("schedule_id", "slot", name="uq_finetune_firings_schedule_slot"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    schedule_id: Mapped[str] = mapped_column(
        ForeignKey("finetune_schedules.id", ondelete="CASCADE")
    )
    slot: Mapped[datetime] = mapped_column()
    run_id: Mapped[str | None] = mapped_column(String(32), default=None)
    skipped: Mapped[str | None] = mapped_column(Text, default=None)
    fired_at: Mapped[datetime] = mapped_column(default=utcnow)
    fired_by: Mapped[str] = mapped_column(String(256), default="")


class FinetuneEvaluation(Base):
    """A closed-loop evaluation of one checkpoint of a run in one job's twin: the request
    (episodes, seed, max_steps, episodes_per_shard), its shards, the aggregated report (success
    rate, Wilson interval, failures by rubric stage, per-episode results and video keys) and
    its machine time."""

    __tablename__ = "finetune_evaluations"
    __table_args__ = (Index("ix_finetune_evaluations_run_created", "run_id", "created_at"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    tenant_id: Mapped[str] = mapped_column(ForeignKey("tenants.id", ondelete="CASCADE"))
    run_id: Mapped[str] = mapped_column(ForeignKey("finetune_runs.id", ondelete="CASCADE"))
    job_id: Mapped[str] = mapped_column(String(32))
    checkpoint_step: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16))  # queued|running|succeeded|failed
    request: Mapped[dict[str, Any]] = mapped_column()
    shards: Mapped[int] = mapped_column(Integer)
    report: Mapped[dict[str, Any] | None] = mapped_column(JSON, default=None)
    machine_s: Mapped[float] = mapped_column(Float, default=0.0)
    gpu_s: Mapped[float] = mapped_column(Float, default=0.0)
    costs: Mapped[list[Any]] = mapped_column(default=list)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(default=None)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)


class FinetuneEvaluationShard(Base):
    """Episodes [first_episode, first_episode + episodes) of an evaluation, run by one task on
    the render queue under a lease; result: its EvaluationReport JSON once done."""

    __tablename__ = "finetune_evaluation_shards"
    __table_args__ = (
        Index("ix_finetune_evaluation_shards_status_lease", "status", "lease_expires_at"),
    )

    evaluation_id: Mapped[str] = mapped_column(
        ForeignKey("finetune_evaluations.id", ondelete="CASCADE"), primary_key=True
    )
    shard: Mapped[int] = mapped_column(Integer, primary_key=True)
    first_episode: Mapped[int] = mapped_column(Integer)
    episodes: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16))  # queued|running|succeeded|failed
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    worker_id: Mapped[str | None] = mapped_column(String(256), default=None)
    lease_expires_at: Mapped[datetime | None] = mapped_column(default=None)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, default=None)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)
