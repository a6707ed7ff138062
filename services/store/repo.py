"""Repository functions over the records: tenants, API keys, jobs, artifacts, costs,
idempotency keys. Keyword-only; the caller owns the session and the transaction."""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Iterable
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from services.core.costs import CostItem
from services.store.models import ApiKey, Artifact, CostEntry, IdempotencyKey, Job, Tenant, utcnow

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
    row = session.execute(
        select(Tenant)
        .join(ApiKey, ApiKey.tenant_id == Tenant.id)
        .where(ApiKey.key_hash == hash_api_key(key), ApiKey.revoked_at.is_(None))
    ).first()
    return row[0] if row else None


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
    session: Session, *, tenant_id: str, status: str | None, limit: int, offset: int
) -> JobPage:
    query = select(Job).where(Job.tenant_id == tenant_id)
    if status:
        query = query.where(Job.status == status)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    items = session.scalars(
        query.order_by(Job.created_at.desc(), Job.id).limit(limit).offset(offset)
    ).all()
    return JobPage(list(items), int(total))


def get_idempotency_key(session: Session, *, tenant_id: str, key: str) -> IdempotencyKey | None:
    return session.get(IdempotencyKey, (tenant_id, key))


def save_idempotency_key(
    session: Session, *, tenant_id: str, key: str, request_sha256: str, job_id: str
) -> None:
    session.add(
        IdempotencyKey(tenant_id=tenant_id, key=key, request_sha256=request_sha256, job_id=job_id)
    )


def record_artifacts(
    session: Session, *, job_id: str, stage: str, shard: int, objects: Iterable
) -> None:
    """Upserts one artifact row per object (a re-run overwrites the same keys)."""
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


def list_artifacts(session: Session, *, job_id: str, stage: str | None = None) -> list[Artifact]:
    query = select(Artifact).where(Artifact.job_id == job_id)
    if stage:
        query = query.where(Artifact.stage == stage)
    return list(session.scalars(query.order_by(Artifact.key)).all())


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
