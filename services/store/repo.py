"""Repository functions over the records: tenants, API keys, jobs, artifacts, costs,
idempotency keys. Keyword-only; the caller owns the session and the transaction."""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import datetime, timedelta
from functools import lru_cache
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, selectinload

from services.core.costs import CostItem
from services.core.quotas import TenantLimits, TenantUsage
from services.store.db import is_postgres
from services.store.models import (
    ApiKey,
    Artifact,
    Batch,
    BatchLine,
    CostEntry,
    FinetuneEvaluation,
    FinetuneEvaluationShard,
    FinetuneFiring,
    FinetuneRun,
    FinetuneSchedule,
    IdempotencyKey,
    Job,
    StageRun,
    Tenant,
    TenantLimit,
    Upload,
    WebhookDelivery,
    WebhookEndpoint,
    utcnow,
)

API_KEY_PREFIX = "dream_"


def hash_api_key(key: str) -> str:
    """SHA-256 hex of a key. Keys are 256-bit random, so a fast hash is enough at rest."""
    return hashlib.sha256(key.encode()).hexdigest()


def create_tenant(session: Session, *, name: str) -> Tenant:
    tenant = Tenant(name=name)
    session.add(tenant)
    session.flush()
    return tenant


def get_tenant_by_name(session: Session, *, name: str) -> Tenant | None:
    return session.scalar(select(Tenant).where(Tenant.name == name))


def tenant_limits(
    session: Session, *, tenant_id: str, defaults: TenantLimits, lock: bool = False
) -> TenantLimits:
    """The tenant's limits: its overrides (tenant_limits row) over `defaults`. With lock, the
    tenant's row is locked (Postgres) so concurrent submissions of one tenant check in turn."""
    if lock and is_postgres(session):
        session.execute(
            select(Tenant.id).where(Tenant.id == tenant_id).with_for_update(key_share=True)
        )
    row = session.get(TenantLimit, tenant_id)
    if row is None:
        return defaults
    return TenantLimits(
        **{
            name: getattr(defaults, name) if getattr(row, name) is None else getattr(row, name)
            for name in TenantLimits.names()
        }
    )


def set_tenant_limits(session: Session, *, tenant_id: str, **limits: float | None) -> TenantLimit:
    """Overrides some of a tenant's limits (names of TenantLimits; None keeps the current)."""
    unknown = set(limits) - set(TenantLimits.names())
    if unknown:
        raise ValueError(f"unknown limits: {', '.join(sorted(unknown))}")
    row = session.get(TenantLimit, tenant_id)
    if row is None:
        row = TenantLimit(tenant_id=tenant_id)
        session.add(row)
    for name, value in limits.items():
        if value is not None:
            setattr(row, name, value)
    session.flush()
    return row


def tenant_usage(session: Session, *, tenant_id: str, now: datetime) -> TenantUsage:
    """What the tenant has in flight now and the machine time it used in the 24 hours before
    `now` (seconds), in three aggregate queries."""
    running = session.scalar(
        select(func.count())
        .select_from(Job)
        .where(Job.tenant_id == tenant_id, Job.status.in_(["queued", "running"]))
    )
    queued = session.scalar(
        select(func.count())
        .select_from(StageRun)
        .join(Job, Job.id == StageRun.job_id)
        .where(Job.tenant_id == tenant_id, StageRun.state.in_(["pending", "queued"]))
    )
    machine = session.scalar(
        select(func.coalesce(func.sum(CostEntry.seconds), 0.0))
        .join(Job, Job.id == CostEntry.job_id)
        .where(
            Job.tenant_id == tenant_id,
            CostEntry.kind == "machine",
            CostEntry.created_at >= now - timedelta(days=1),
        )
    )
    return TenantUsage(int(running or 0), int(queued or 0), float(machine or 0.0))


def create_api_key(session: Session, *, tenant_id: str, label: str = "") -> tuple[ApiKey, str]:
    """Returns the record and the plaintext key; only the record is stored."""
    plaintext = API_KEY_PREFIX + secrets.token_urlsafe(32)
    record = ApiKey(
        tenant_id=tenant_id,
        key_hash=hash_api_key(plaintext),
        prefix=plaintext[: len(API_KEY_PREFIX) + 6],
        label=label,
    )
    session.add(record)
    session.flush()
    return record, plaintext


def tenant_for_api_key(session: Session, *, key: str) -> Tenant | None:
    return tenant_for_key_hash(session, key_hash=hash_api_key(key))


def tenant_for_key_hash(session: Session, *, key_hash: str) -> Tenant | None:
    """The tenant of the unrevoked key whose hash_api_key is `key_hash`, or None."""
    row = session.execute(
        select(Tenant)
        .join(ApiKey, ApiKey.tenant_id == Tenant.id)
        .where(ApiKey.key_hash == key_hash, ApiKey.revoked_at.is_(None))
    ).first()
    return row[0] if row else None


def active_api_key(session: Session, *, key: str) -> ApiKey | None:
    """The unrevoked key record matching a plaintext key (the dashboard's sign-in)."""
    return session.scalar(
        select(ApiKey).where(ApiKey.key_hash == hash_api_key(key), ApiKey.revoked_at.is_(None))
    )


def active_api_key_by_id(session: Session, *, key_id: str, tenant_id: str) -> ApiKey | None:
    """The key record with this id when it belongs to the tenant and is not revoked (a
    dashboard session ends when its key is revoked)."""
    return session.scalar(
        select(ApiKey).where(
            ApiKey.id == key_id, ApiKey.tenant_id == tenant_id, ApiKey.revoked_at.is_(None)
        )
    )


def revoke_api_key(session: Session, *, key_id: str) -> None:
    key = session.get(ApiKey, key_id)
    if key is not None and key.revoked_at is None:
        key.revoked_at = utcnow()


def api_keys_matching(session: Session, *, id_or_prefix: str) -> list[ApiKey]:
    """Key records (revoked ones too) whose id, shown prefix (`dream_` + 6 characters) or
    plaintext key is `id_or_prefix`; more than one only for an ambiguous prefix."""
    return list(
        session.scalars(
            select(ApiKey)
            .where(
                (ApiKey.id == id_or_prefix)
                | (ApiKey.prefix == id_or_prefix)
                | (ApiKey.key_hash == hash_api_key(id_or_prefix))
            )
            .order_by(ApiKey.created_at)
        )
    )


def get_job(session: Session, *, tenant_id: str | None, job_id: str) -> Job | None:
    """A job by id; with tenant_id, only when it belongs to that tenant."""
    query = select(Job).where(Job.id == job_id)
    if tenant_id is not None:
        query = query.where(Job.tenant_id == tenant_id)
    return session.scalar(query)


@dataclass(frozen=True)
class JobPage:
    items: list[Job]
    total: int


def list_jobs(
    session: Session,
    *,
    tenant_id: str,
    status: str | None,
    limit: int,
    offset: int,
    text: str | None = None,
) -> JobPage:
    """A page of the tenant's jobs, newest first; `text` matches inside the instruction
    (case-insensitive)."""
    query = select(Job).where(Job.tenant_id == tenant_id)
    if status:
        query = query.where(Job.status == status)
    if text:
        escaped = text.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
        query = query.where(Job.instruction.ilike(f"%{escaped}%", escape="\\"))
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    items = session.scalars(
        query.order_by(Job.created_at.desc(), Job.id).limit(limit).offset(offset)
    ).all()
    return JobPage(list(items), int(total))


def shard_counts(session: Session, *, job_ids: list[str]) -> dict[str, tuple[int, int]]:
    """Per job: (succeeded shards, all shards), in one query (the job list's progress)."""
    if not job_ids:
        return {}
    rows = session.execute(
        select(
            StageRun.job_id,
            func.count().filter(StageRun.state == "succeeded"),
            func.count(),
        )
        .where(StageRun.job_id.in_(job_ids))
        .group_by(StageRun.job_id)
    ).all()
    return {job_id: (int(done), int(total)) for job_id, done, total in rows}


def get_idempotency_key(session: Session, *, tenant_id: str, key: str) -> IdempotencyKey | None:
    return session.get(IdempotencyKey, (tenant_id, key))


def save_idempotency_key(
    session: Session, *, tenant_id: str, key: str, request_sha256: str, job_id: str
) -> None:
    session.add(
        IdempotencyKey(tenant_id=tenant_id, key=key, request_sha256=request_sha256, job_id=job_id)
    )


@lru_cache(maxsize=1)
def _artifact_upsert():
    """INSERT INTO artifacts ... ON CONFLICT (key) DO UPDATE (Postgres), built once: executed
    with one parameter set per object."""
    from sqlalchemy.dialects.postgresql import insert as pg_insert

    stmt = pg_insert(Artifact.__table__)
    return stmt.on_conflict_do_update(
        index_elements=["key"],
        set_={
            "size": stmt.excluded.size,
            "sha256": stmt.excluded.sha256,
            "created_at": stmt.excluded.created_at,
        },
    )


def record_artifacts(
    session: Session, *, job_id: str, stage: str, shard: int, objects: Iterable
) -> None:
    """Upserts one artifact row per object (a re-run overwrites the same keys); on Postgres in
    one INSERT ... ON CONFLICT (key) DO UPDATE."""
    objects = list({obj.key: obj for obj in objects}.values())  # the last one per key wins
    if objects and is_postgres(session):
        now = utcnow()
        session.execute(
            _artifact_upsert(),
            [
                {
                    "job_id": job_id,
                    "stage": stage,
                    "shard": shard,
                    "key": obj.key,
                    "size": obj.size,
                    "sha256": obj.sha256,
                    "created_at": now,
                }
                for obj in objects
            ],
        )
        keys = {obj.key for obj in objects}
        for cached in list(session.identity_map.values()):  # now older than the database
            if isinstance(cached, Artifact) and cached.key in keys:
                session.expire(cached)
        return
    for obj in objects:
        existing = session.scalar(select(Artifact).where(Artifact.key == obj.key))
        if existing is None:
            session.add(
                Artifact(
                    job_id=job_id,
                    stage=stage,
                    shard=shard,
                    key=obj.key,
                    size=obj.size,
                    sha256=obj.sha256,
                )
            )
        else:
            existing.size, existing.sha256, existing.created_at = obj.size, obj.sha256, utcnow()


def list_artifacts(
    session: Session,
    *,
    job_id: str,
    stage: str | None = None,
    after_key: str | None = None,
    limit: int | None = None,
) -> list[Artifact]:
    """A job's artifacts by key; a page of them with after_key (keys greater than it) and
    limit."""
    query = select(Artifact).where(Artifact.job_id == job_id)
    if stage:
        query = query.where(Artifact.stage == stage)
    if after_key is not None:
        query = query.where(Artifact.key > after_key)
    query = query.order_by(Artifact.key)
    if limit is not None:
        query = query.limit(limit)
    return list(session.scalars(query).all())


def add_costs(
    session: Session,
    *,
    job_id: str,
    items: Iterable[CostItem],
    stage: str = "",
    shard: int = -1,
    attempt: int = 0,
) -> None:
    for item in items:
        session.add(
            CostEntry(
                job_id=job_id,
                kind=item.kind,
                category=item.category,
                source=item.source,
                seconds=item.seconds,
                stage=stage,
                shard=shard,
                attempt=attempt,
                worker_kind=item.worker_kind,
            )
        )


def list_costs(session: Session, *, job_id: str) -> list[CostEntry]:
    return list(
        session.scalars(
            select(CostEntry).where(CostEntry.job_id == job_id).order_by(CostEntry.id)
        ).all()
    )


def list_jobs_created_between(
    session: Session, *, tenant_id: str, since: datetime | None, until: datetime | None
) -> list[Job]:
    """A tenant's jobs created in [since, until) (either bound open when None), oldest first,
    with their stage rows loaded."""
    query = select(Job).where(Job.tenant_id == tenant_id).options(selectinload(Job.stages))
    if since is not None:
        query = query.where(Job.created_at >= since)
    if until is not None:
        query = query.where(Job.created_at < until)
    return list(session.scalars(query.order_by(Job.created_at, Job.id)).all())


def list_costs_of_jobs(session: Session, *, job_ids: Iterable[str]) -> dict[str, list[CostEntry]]:
    """The cost entries of several jobs, by job id (every id present, possibly empty)."""
    ids = list(job_ids)
    out: dict[str, list[CostEntry]] = {job_id: [] for job_id in ids}
    for start in range(0, len(ids), 500):  # bounded IN lists
        chunk = ids[start : start + 500]
        query = select(CostEntry).where(CostEntry.job_id.in_(chunk)).order_by(CostEntry.id)
        for entry in session.scalars(query):
            out[entry.job_id].append(entry)
    return out


WEBHOOK_PENDING, WEBHOOK_SENDING = "pending", "sending"
WEBHOOK_SUCCEEDED, WEBHOOK_FAILED = "succeeded", "failed"


def create_webhook_endpoint(
    session: Session, *, tenant_id: str, url: str, events: list[str], secret: str
) -> WebhookEndpoint:
    endpoint = WebhookEndpoint(tenant_id=tenant_id, url=url, events=events, secret=secret)
    session.add(endpoint)
    session.flush()
    return endpoint


def list_webhook_endpoints(session: Session, *, tenant_id: str) -> list[WebhookEndpoint]:
    """The tenant's active (not deleted) endpoints, oldest first."""
    return list(
        session.scalars(
            select(WebhookEndpoint)
            .where(WebhookEndpoint.tenant_id == tenant_id, WebhookEndpoint.disabled_at.is_(None))
            .order_by(WebhookEndpoint.created_at, WebhookEndpoint.id)
        ).all()
    )


def get_webhook_endpoint(
    session: Session, *, tenant_id: str, endpoint_id: str
) -> WebhookEndpoint | None:
    """An active endpoint of this tenant (another tenant's is None, like a missing one)."""
    return session.scalar(
        select(WebhookEndpoint).where(
            WebhookEndpoint.id == endpoint_id,
            WebhookEndpoint.tenant_id == tenant_id,
            WebhookEndpoint.disabled_at.is_(None),
        )
    )


def disable_webhook_endpoint(session: Session, *, endpoint: WebhookEndpoint) -> None:
    """Deletes an endpoint for its tenant: no new events, undelivered ones are given up."""
    now = utcnow()
    endpoint.disabled_at = now
    session.execute(
        update(WebhookDelivery)
        .where(
            WebhookDelivery.endpoint_id == endpoint.id,
            WebhookDelivery.status.in_([WEBHOOK_PENDING, WEBHOOK_SENDING]),
        )
        .values(status=WEBHOOK_FAILED, last_error="endpoint deleted", finished_at=now)
    )


def list_webhook_deliveries(
    session: Session, *, endpoint_id: str, limit: int, offset: int
) -> list[WebhookDelivery]:
    return list(
        session.scalars(
            select(WebhookDelivery)
            .where(WebhookDelivery.endpoint_id == endpoint_id)
            .order_by(WebhookDelivery.created_at.desc(), WebhookDelivery.id.desc())
            .limit(limit)
            .offset(offset)
        ).all()
    )


def add_webhook_event(
    session: Session, *, tenant_id: str, event_id: str, event_type: str, body: dict[str, Any]
) -> list[WebhookDelivery]:
    """Writes one outbox row per active endpoint of the tenant subscribed to `event_type`, in
    the caller's transaction (the one that made the event true), due now."""
    now = utcnow()
    rows = []
    for endpoint in list_webhook_endpoints(session, tenant_id=tenant_id):
        if event_type not in (endpoint.events or []):
            continue
        row = WebhookDelivery(
            endpoint_id=endpoint.id,
            event_id=event_id,
            event_type=event_type,
            payload=body,
            status=WEBHOOK_PENDING,
            attempts=0,
            next_attempt_at=now,
            attempts_log=[],
            created_at=now,
        )
        session.add(row)
        rows.append(row)
    session.flush()
    return rows


def claim_due_webhook_deliveries(
    session: Session, *, now: datetime, claim_s: float, limit: int
) -> list[tuple[WebhookDelivery, WebhookEndpoint]]:
    """Takes up to `limit` deliveries whose next attempt is due (pending, or sending with a
    claim that expired because its worker was lost): one more attempt counted, claimed until
    now + claim_s. FOR UPDATE SKIP LOCKED on Postgres, so concurrent workers take disjoint rows;
    the caller commits before sending."""
    query = (
        select(WebhookDelivery)
        .where(
            WebhookDelivery.status.in_([WEBHOOK_PENDING, WEBHOOK_SENDING]),
            WebhookDelivery.next_attempt_at <= now,
        )
        .order_by(WebhookDelivery.next_attempt_at, WebhookDelivery.id)
        .limit(limit)
    )
    if is_postgres(session):
        query = query.with_for_update(skip_locked=True)
    claimed = []
    for row in session.scalars(query).all():
        endpoint = session.get(WebhookEndpoint, row.endpoint_id)
        row.status = WEBHOOK_SENDING
        row.attempts += 1
        row.next_attempt_at = now + timedelta(seconds=claim_s)
        claimed.append((row, endpoint))
    session.flush()
    return claimed


def record_webhook_attempt(
    session: Session,
    *,
    delivery_id: int,
    attempt: int,
    status: str,
    next_attempt_at: datetime | None,
    status_code: int | None,
    error: str | None,
    log_entry: dict[str, Any],
) -> bool:
    """Stores one attempt's outcome; False (nothing written) when the row moved on meanwhile
    (deleted endpoint, or a later claim after this one's expired)."""
    row = session.get(WebhookDelivery, delivery_id)
    if row is None or row.status != WEBHOOK_SENDING or row.attempts != attempt:
        return False
    row.status, row.next_attempt_at = status, next_attempt_at
    row.last_status_code, row.last_error = status_code, error
    row.attempts_log = [*(row.attempts_log or []), log_entry]
    if status in (WEBHOOK_SUCCEEDED, WEBHOOK_FAILED):
        row.finished_at = utcnow()
    return True


def get_upload(session: Session, *, tenant_id: str, upload_id: str) -> Upload | None:
    """An upload by id, only when it belongs to that tenant."""
    return session.scalar(
        select(Upload).where(Upload.id == upload_id, Upload.tenant_id == tenant_id)
    )


def get_upload_by_sha256(session: Session, *, tenant_id: str, sha256: str) -> Upload | None:
    return session.scalar(
        select(Upload).where(Upload.tenant_id == tenant_id, Upload.sha256 == sha256)
    )


def create_upload(
    session: Session,
    *,
    tenant_id: str,
    sha256: str,
    size: int,
    kind: str,
    filename: str,
    key: str,
    probe: dict[str, Any],
) -> Upload:
    """Raises IntegrityError when the tenant already has an upload with these bytes."""
    upload = Upload(
        tenant_id=tenant_id,
        sha256=sha256,
        size=size,
        kind=kind,
        filename=filename,
        key=key,
        probe=probe,
    )
    session.add(upload)
    session.flush()
    return upload


def create_batch(session: Session, *, tenant_id: str, line_count: int) -> Batch:
    batch = Batch(tenant_id=tenant_id, line_count=line_count)
    session.add(batch)
    session.flush()
    return batch


def get_batch(session: Session, *, tenant_id: str, batch_id: str) -> Batch | None:
    """A batch by id, only when it belongs to that tenant."""
    return session.scalar(select(Batch).where(Batch.id == batch_id, Batch.tenant_id == tenant_id))


def add_batch_line(
    session: Session,
    *,
    batch_id: str,
    line: int,
    status: int,
    job_id: str | None = None,
    replayed: bool = False,
    errors: list[dict[str, Any]] | None = None,
) -> None:
    session.add(
        BatchLine(
            batch_id=batch_id,
            line=line,
            status=status,
            job_id=job_id,
            replayed=replayed,
            errors=errors or [],
        )
    )


def list_batch_lines(session: Session, *, batch_id: str) -> list[BatchLine]:
    return list(
        session.scalars(
            select(BatchLine).where(BatchLine.batch_id == batch_id).order_by(BatchLine.line)
        ).all()
    )


@dataclass(frozen=True)
class BatchJobProgress:
    job: Job
    shards: int
    shards_succeeded: int


def batch_job_progress(session: Session, *, batch_id: str) -> list[BatchJobProgress]:
    """Each distinct job of a batch with its stage-shard counts (total, succeeded), in line
    order; two queries whatever the batch size."""
    job_ids = list(
        dict.fromkeys(
            session.scalars(
                select(BatchLine.job_id)
                .where(BatchLine.batch_id == batch_id, BatchLine.job_id.is_not(None))
                .order_by(BatchLine.line)
            ).all()
        )
    )
    if not job_ids:
        return []
    jobs = {j.id: j for j in session.scalars(select(Job).where(Job.id.in_(job_ids))).all()}
    totals: dict[str, int] = {}
    succeeded: dict[str, int] = {}
    for job_id, state, n in session.execute(
        select(StageRun.job_id, StageRun.state, func.count())
        .where(StageRun.job_id.in_(job_ids))
        .group_by(StageRun.job_id, StageRun.state)
    ).all():
        totals[job_id] = totals.get(job_id, 0) + n
        if state == "succeeded":
            succeeded[job_id] = n
    return [
        BatchJobProgress(jobs[j], totals.get(j, 0), succeeded.get(j, 0))
        for j in job_ids
        if j in jobs
    ]


# --- fine-tune runs and schedules ---------------------------------------------------------

FINETUNE_ACTIVE = ("queued", "running")
FINETUNE_FINAL = ("succeeded", "failed", "cancelled")


def succeeded_jobs(
    session: Session,
    *,
    tenant_id: str,
    job_ids: list[str] | None = None,
    labels: list[str] | None = None,
    finished_after: datetime | None = None,
) -> list[Job]:
    """The tenant's succeeded jobs, oldest finished first: those in `job_ids` when given, those
    carrying every label in `labels`, finished after `finished_after`."""
    query = select(Job).where(Job.tenant_id == tenant_id, Job.status == "succeeded")
    if job_ids is not None:
        query = query.where(Job.id.in_(job_ids))
    if finished_after is not None:
        query = query.where(Job.finished_at > finished_after)
    jobs = list(session.scalars(query.order_by(Job.finished_at, Job.id)).all())
    if labels:
        wanted = set(labels)
        jobs = [j for j in jobs if wanted <= set(j.labels or [])]
    return jobs


def create_finetune_run(
    session: Session,
    *,
    tenant_id: str,
    request: dict[str, Any],
    dataset_job_ids: list[str],
    schedule_id: str | None = None,
) -> FinetuneRun:
    run = FinetuneRun(
        tenant_id=tenant_id,
        schedule_id=schedule_id,
        status="queued",
        request=request,
        dataset_job_ids=dataset_job_ids,
        metrics=[],
        checkpoints=[],
        costs=[],
    )
    session.add(run)
    session.flush()
    return run


def get_finetune_run(session: Session, *, tenant_id: str | None, run_id: str) -> FinetuneRun | None:
    """A run by id; with tenant_id, only when it belongs to that tenant."""
    query = select(FinetuneRun).where(FinetuneRun.id == run_id)
    if tenant_id is not None:
        query = query.where(FinetuneRun.tenant_id == tenant_id)
    return session.scalar(query)


def list_finetune_runs(
    session: Session, *, tenant_id: str, limit: int, offset: int, schedule_id: str | None = None
) -> tuple[list[FinetuneRun], int]:
    """A page of the tenant's runs, newest first, and their total."""
    query = select(FinetuneRun).where(FinetuneRun.tenant_id == tenant_id)
    if schedule_id is not None:
        query = query.where(FinetuneRun.schedule_id == schedule_id)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    items = session.scalars(
        query.order_by(FinetuneRun.created_at.desc(), FinetuneRun.id).limit(limit).offset(offset)
    ).all()
    return list(items), int(total)


def claim_finetune_run(
    session: Session, *, run_id: str, worker_id: str, lease_s: float, now: datetime
) -> FinetuneRun | None:
    """Takes the run for this worker (queued, or running under a lease that expired: its worker
    was lost), one more attempt counted; None when it is final or another worker holds it."""
    query = select(FinetuneRun).where(FinetuneRun.id == run_id)
    if is_postgres(session):
        query = query.with_for_update()
    run = session.scalar(query)
    if run is None or run.status in FINETUNE_FINAL:
        return None
    if run.status == "running" and run.lease_expires_at and run.lease_expires_at > now:
        return None
    run.status, run.worker_id = "running", worker_id
    run.attempts += 1
    run.lease_expires_at = now + timedelta(seconds=lease_s)
    run.started_at = run.started_at or now
    session.flush()
    return run


def stalled_finetune_runs(
    session: Session, *, now: datetime, queued_before: datetime, running_before: datetime
) -> list[str]:
    """Ids of runs to send again: running under an expired lease and not touched since
    `running_before` (its worker was lost; not re-sent at every sweep), or queued and not
    touched since `queued_before` (a lost message)."""
    return list(
        session.scalars(
            select(FinetuneRun.id).where(
                (
                    (FinetuneRun.status == "running")
                    & (FinetuneRun.lease_expires_at < now)
                    & (FinetuneRun.updated_at < running_before)
                )
                | ((FinetuneRun.status == "queued") & (FinetuneRun.updated_at < queued_before))
            )
        ).all()
    )


def create_finetune_schedule(
    session: Session,
    *,
    tenant_id: str,
    template: dict[str, Any],
    cron: str | None,
    every_s: int | None,
    on_new_demos: int | None,
    enabled: bool,
    anchor_at: datetime,
    next_fire_at: datetime | None,
) -> FinetuneSchedule:
    schedule = FinetuneSchedule(
        tenant_id=tenant_id,
        template=template,
        cron=cron,
        every_s=every_s,
        on_new_demos=on_new_demos,
        enabled=enabled,
        anchor_at=anchor_at,
        next_fire_at=next_fire_at,
    )
    session.add(schedule)
    session.flush()
    return schedule


def get_finetune_schedule(
    session: Session, *, tenant_id: str, schedule_id: str
) -> FinetuneSchedule | None:
    return session.scalar(
        select(FinetuneSchedule).where(
            FinetuneSchedule.id == schedule_id, FinetuneSchedule.tenant_id == tenant_id
        )
    )


def list_finetune_schedules(session: Session, *, tenant_id: str) -> list[FinetuneSchedule]:
    return list(
        session.scalars(
            select(FinetuneSchedule)
            .where(FinetuneSchedule.tenant_id == tenant_id)
            .order_by(FinetuneSchedule.created_at, FinetuneSchedule.id)
        ).all()
    )


def due_finetune_schedules(session: Session, *, now: datetime) -> list[FinetuneSchedule]:
    """Enabled schedules whose next firing is due (clocked) or that have an event trigger,
    locked for this transaction; rows another firing process holds are skipped."""
    query = (
        select(FinetuneSchedule)
        .where(
            FinetuneSchedule.enabled.is_(True),
            (FinetuneSchedule.next_fire_at <= now) | FinetuneSchedule.on_new_demos.is_not(None),
        )
        .order_by(FinetuneSchedule.next_fire_at, FinetuneSchedule.id)
    )
    if is_postgres(session):
        query = query.with_for_update(skip_locked=True)
    return list(session.scalars(query).all())


def record_firing(
    session: Session, *, schedule_id: str, slot: datetime, fired_by: str
) -> FinetuneFiring | None:
    """Inserts the (schedule, slot) firing row in a savepoint; None when that slot has fired
    already (the unique constraint refused it), which is what keeps firing exactly once."""
    firing = FinetuneFiring(schedule_id=schedule_id, slot=slot, fired_by=fired_by)
    try:
        with session.begin_nested():
            session.add(firing)
            session.flush()
    except IntegrityError:
        return None
    return firing


def list_firings(session: Session, *, schedule_id: str, limit: int = 50) -> list[FinetuneFiring]:
    """The schedule's latest firings, newest slot first."""
    return list(
        session.scalars(
            select(FinetuneFiring)
            .where(FinetuneFiring.schedule_id == schedule_id)
            .order_by(FinetuneFiring.slot.desc())
            .limit(limit)
        ).all()
    )


# --- evaluations of fine-tune checkpoints -----------------------------------------------------


def create_finetune_evaluation(
    session: Session,
    *,
    tenant_id: str,
    run_id: str,
    job_id: str,
    checkpoint_step: int,
    request: dict[str, Any],
    episodes: int,
    episodes_per_shard: int,
) -> FinetuneEvaluation:
    """The evaluation row and its shards (ceil(episodes / episodes_per_shard), in order)."""
    shards = -(-episodes // episodes_per_shard)
    evaluation = FinetuneEvaluation(
        tenant_id=tenant_id,
        run_id=run_id,
        job_id=job_id,
        checkpoint_step=checkpoint_step,
        status="queued",
        request=request,
        shards=shards,
        costs=[],
    )
    session.add(evaluation)
    session.flush()
    for k in range(shards):
        first = k * episodes_per_shard
        session.add(
            FinetuneEvaluationShard(
                evaluation_id=evaluation.id,
                shard=k,
                first_episode=first,
                episodes=min(episodes_per_shard, episodes - first),
                status="queued",
            )
        )
    session.flush()
    return evaluation


def get_finetune_evaluation(
    session: Session, *, tenant_id: str | None, run_id: str | None, evaluation_id: str
) -> FinetuneEvaluation | None:
    """An evaluation by id; with tenant_id / run_id, only when it belongs to them."""
    query = select(FinetuneEvaluation).where(FinetuneEvaluation.id == evaluation_id)
    if tenant_id is not None:
        query = query.where(FinetuneEvaluation.tenant_id == tenant_id)
    if run_id is not None:
        query = query.where(FinetuneEvaluation.run_id == run_id)
    return session.scalar(query)


def list_finetune_evaluations(session: Session, *, run_id: str) -> list[FinetuneEvaluation]:
    """A run's evaluations, newest first."""
    return list(
        session.scalars(
            select(FinetuneEvaluation)
            .where(FinetuneEvaluation.run_id == run_id)
            .order_by(FinetuneEvaluation.created_at.desc(), FinetuneEvaluation.id)
        ).all()
    )


def list_evaluation_shards(
    session: Session, *, evaluation_id: str
) -> list[FinetuneEvaluationShard]:
    return list(
        session.scalars(
            select(FinetuneEvaluationShard)
            .where(FinetuneEvaluationShard.evaluation_id == evaluation_id)
            .order_by(FinetuneEvaluationShard.shard)
        ).all()
    )


def claim_evaluation_shard(
    session: Session,
    *,
    evaluation_id: str,
    shard: int,
    worker_id: str,
    lease_s: float,
    now: datetime,
) -> FinetuneEvaluationShard | None:
    """Takes the shard for this worker (queued, or running under an expired lease), one more
    attempt counted; None when it is final, another worker holds it or the evaluation ended."""
    query = select(FinetuneEvaluationShard).where(
        FinetuneEvaluationShard.evaluation_id == evaluation_id,
        FinetuneEvaluationShard.shard == shard,
    )
    if is_postgres(session):
        query = query.with_for_update()
    row = session.scalar(query)
    if row is None or row.status in ("succeeded", "failed"):
        return None
    if row.status == "running" and row.lease_expires_at and row.lease_expires_at > now:
        return None
    evaluation = session.get(FinetuneEvaluation, evaluation_id)
    if evaluation is None or evaluation.status in ("succeeded", "failed"):
        return None
    row.status, row.worker_id = "running", worker_id
    row.attempts += 1
    row.lease_expires_at = now + timedelta(seconds=lease_s)
    if evaluation.status == "queued":
        evaluation.status, evaluation.started_at = "running", now
    session.flush()
    return row


def stalled_evaluation_shards(
    session: Session, *, now: datetime, queued_before: datetime
) -> list[tuple[str, int]]:
    """(evaluation, shard) pairs to send again: running under an expired lease (its worker was
    lost), or queued and not touched since `queued_before` (a lost message)."""
    rows = session.execute(
        select(FinetuneEvaluationShard.evaluation_id, FinetuneEvaluationShard.shard)
        .join(FinetuneEvaluation, FinetuneEvaluation.id == FinetuneEvaluationShard.evaluation_id)
        .where(
            FinetuneEvaluation.status.in_(("queued", "running")),
            (
                (FinetuneEvaluationShard.status == "running")
                & (FinetuneEvaluationShard.lease_expires_at < now)
            )
            | (
                (FinetuneEvaluationShard.status == "queued")
                & (FinetuneEvaluationShard.updated_at < queued_before)
            ),
        )
    ).all()
    return [(e, int(k)) for e, k in rows]
