"""The orchestrator: creates jobs with their stage rows, claims and completes shards, and
advances each job's DAG in the database (Postgres is the source of truth; Redis only carries
messages). Every function here takes a session and returns the shards that became ready; the
caller (Celery task, API route or embedded executor) enqueues them after commit."""

from __future__ import annotations

import logging
import math
import os
import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Literal

from sqlalchemy import func, insert, select, update
from sqlalchemy.orm import Session

from services.core.costs import CostItem
from services.core.dag import (
    ELASTIC_STAGES,
    TERMINAL_JOB_STATES,
    TERMINAL_STAGE_STATES,
    DagNode,
    JobState,
    StageState,
    augment_extension,
    augment_trials_per_shard,
)
from services.core.manifest import Generation
from services.settings import get_settings
from services.store import repo
from services.store.db import is_postgres
from services.store.models import Job, StageRun, utcnow
from services.workers.attempt_outputs import parse_staging_key, staging_prefix
from services.workers.webhooks import emit_dataset_published, emit_job_finished

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ShardRef:
    """Enough to enqueue a shard: the row id travels in the message, the queue routes it."""

    stage_run_id: int
    job_id: str
    stage: str
    shard: int
    queue: str


def _ref(row: StageRun) -> ShardRef:
    return ShardRef(row.id, row.job_id, row.stage, row.shard, row.queue)


def worker_identity() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _holder_is_dead(worker_id: str | None) -> bool:
    """True when the holder ran on this host and its process is gone (a killed pool child)."""
    if not worker_id or ":" not in worker_id:
        return False
    host, _, pid = worker_id.rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def create_job(
    session: Session,
    *,
    job_id: str,
    tenant_id: str,
    manifest: dict,
    dag: list[DagNode],
    upload_key: str,
    upload_filename: str,
    upload_size: int,
    upload_sha256: str,
    video_probe: dict,
    human_costs: list[CostItem],
    max_inflight: int | None = None,
) -> tuple[Job, list[ShardRef]]:
    """Inserts the job, one PENDING row per stage shard (in one bulk INSERT) and the human
    costs known now; then advances the DAG (roots become QUEUED, up to the tenant's
    `max_inflight` per queue). Returns the job and the shards to enqueue."""
    job = Job(
        id=job_id,
        tenant_id=tenant_id,
        status=JobState.QUEUED,
        instruction=manifest["instruction"],
        manifest=manifest,
        dag=[n.to_dict() for n in dag],
        upload_key=upload_key,
        upload_filename=upload_filename,
        upload_size=upload_size,
        upload_sha256=upload_sha256,
        video_probe=video_probe,
    )
    session.add(job)
    session.flush()  # the job row first: costs reference it without an ORM relationship
    _insert_pending_shards(session, job_id=job_id, node=None, dag=dag, ready_at=None)
    repo.add_costs(session, job_id=job_id, items=human_costs)
    session.flush()
    return job, advance_job(session, job_id=job_id, available=None, max_inflight=max_inflight)


def _insert_pending_shards(
    session: Session,
    *,
    job_id: str,
    node: DagNode | None,
    dag: list[DagNode],
    ready_at: datetime | None,
    first_shard: int = 0,
) -> None:
    """One executemany INSERT of PENDING rows: every shard of `dag` (node None), or shards
    first_shard .. node.shards - 1 of one node (an elastic extension)."""
    shards = (
        [(n, range(n.shards)) for n in dag]
        if node is None
        else [(node, range(first_shard, node.shards))]
    )
    rows = [
        {
            "job_id": job_id,
            "stage": n.stage,
            "shard": shard,
            "queue": str(n.queue),
            "state": StageState.PENDING,
            "ready_at": ready_at,
            "attempts": 0,
            "deliveries": 0,
            "transient_retries": 0,
            "metrics": {},
        }
        for n, numbers in shards
        for shard in numbers
    ]
    if rows:
        session.execute(insert(StageRun), rows)


def _inflight_cap(max_inflight: int | None) -> int:
    return get_settings().max_inflight_shards if max_inflight is None else max_inflight


def release_held_shards(
    session: Session, *, tenant_id: str, queue: str, max_inflight: int | None = None
) -> list[ShardRef]:
    """Fairness: moves the tenant's oldest ready-but-held shards of `queue` (PENDING with
    ready_at) to QUEUED while it has fewer than `max_inflight` queued or running there, so one
    tenant's backlog waits in Postgres instead of in front of other tenants in the broker."""
    cap = _inflight_cap(max_inflight)
    in_flight = session.scalar(
        select(func.count())
        .select_from(StageRun)
        .join(Job, Job.id == StageRun.job_id)
        .where(
            Job.tenant_id == tenant_id,
            StageRun.queue == queue,
            StageRun.state.in_([StageState.QUEUED, StageState.RUNNING]),
        )
    )
    room = cap - int(in_flight or 0)
    if room <= 0:
        return []
    query = (
        select(StageRun)
        .join(Job, Job.id == StageRun.job_id)
        .where(
            Job.tenant_id == tenant_id,
            Job.status.in_([JobState.QUEUED, JobState.RUNNING]),
            StageRun.queue == queue,
            StageRun.state == StageState.PENDING,
            StageRun.ready_at.is_not(None),
        )
        .order_by(StageRun.ready_at, StageRun.id)
        .limit(room)
    )
    now = utcnow()
    if is_postgres(session):
        return _release_picked(session, query.with_for_update(skip_locked=True, of=StageRun), now)
    rows = session.scalars(query).all()
    for row in rows:
        row.state, row.enqueued_at = StageState.QUEUED, now
    return [_ref(r) for r in rows]


def _release_picked(session: Session, query, now: datetime) -> list[ShardRef]:
    """release_held_shards on Postgres: the rows `query` picks (locked, SKIP LOCKED) become
    QUEUED in the same statement (UPDATE ... FROM the picked rows RETURNING), in ready order."""
    stages = StageRun.__table__
    picked = query.with_only_columns(StageRun.id).cte("picked")
    got = session.execute(
        update(stages)
        .where(stages.c.id == picked.c.id)
        .values(state=StageState.QUEUED, enqueued_at=now)
        .returning(
            stages.c.id,
            stages.c.job_id,
            stages.c.stage,
            stages.c.shard,
            stages.c.queue,
            stages.c.ready_at,
        )
    ).all()
    got.sort(key=lambda r: (r.ready_at, r.id))
    for r in got:
        _expire_cached(session, StageRun, r.id)
    return [ShardRef(r.id, r.job_id, r.stage, r.shard, r.queue) for r in got]


def _lock_job(session: Session, job_id: str) -> Job | None:
    """SELECT ... FOR NO KEY UPDATE: serialises advances of one job without conflicting with
    the KEY SHARE locks that inserting costs/artifacts (foreign keys to jobs) takes."""
    query = select(Job).where(Job.id == job_id)
    if is_postgres(session):
        query = query.with_for_update(key_share=True)
    return session.scalar(query)


def _fail_job(session: Session, job: Job, reason: str, now: datetime) -> None:
    job.status = JobState.FAILED
    job.error = reason
    job.finished_at = now
    emit_job_finished(session, job=job)  # the outbox row commits with the terminal state
    session.execute(
        update(StageRun)
        .where(
            StageRun.job_id == job.id, StageRun.state.in_([StageState.PENDING, StageState.QUEUED])
        )
        .values(state=StageState.CANCELLED, error="job failed: " + reason, finished_at=now)
    )


def advance_job(
    session: Session,
    *,
    job_id: str,
    available: set[str] | frozenset[str] | None,
    max_inflight: int | None = None,
) -> list[ShardRef]:
    """Moves a job forward: PENDING shards whose inputs are complete become ready (ready_at)
    and QUEUED as far as the tenant's `max_inflight` per queue allows (the rest are held and
    released as shards finish, see release_held_shards; the refs returned may be shards of
    the tenant's other jobs, released in ready order); a failed
    shard or an unavailable stage fails the job once no shard is in flight; a complete DAG
    succeeds it. Fan-in counts
    distinct succeeded shard ids in the database, under a lock on the job row, so a shard
    delivered twice can never release its successors twice. `available`=None skips the
    availability check (used at creation; the check happens when a stage becomes ready)."""
    return _advance(session, job_id=job_id, available=available, max_inflight=max_inflight)[0]


@dataclass(frozen=True)
class _StageCounts:
    """A job's shards by stage: in flight, failed, distinct succeeded shard ids, PENDING (and
    of those, not yet ready): what advance_job decides from, in one grouped query."""

    in_flight: int
    failed: int
    done: dict[str, int]
    pending: dict[str, int]
    unready: dict[str, int]


def _stage_counts(session: Session, job_id: str) -> _StageCounts:
    rows = session.execute(
        select(
            StageRun.stage,
            StageRun.state,
            StageRun.ready_at.is_(None),
            func.count(),
            func.count(func.distinct(StageRun.shard)),
        )
        .where(StageRun.job_id == job_id)
        .group_by(StageRun.stage, StageRun.state, StageRun.ready_at.is_(None))
    ).all()
    in_flight = failed = 0
    done: dict[str, int] = {}
    pending: dict[str, int] = {}
    unready: dict[str, int] = {}
    for stage, state, not_ready, count, distinct_shards in rows:
        if state in (StageState.QUEUED, StageState.RUNNING):
            in_flight += count
        elif state == StageState.FAILED:
            failed += count
        elif state == StageState.SUCCEEDED:
            # distinct per (ready_at null/not null) group: a shard id succeeds in one row only
            done[stage] = done.get(stage, 0) + distinct_shards
        elif state == StageState.PENDING:
            pending[stage] = pending.get(stage, 0) + count
            if not_ready:
                unready[stage] = unready.get(stage, 0) + count
    return _StageCounts(in_flight, failed, done, pending, unready)


def _advance(
    session: Session,
    *,
    job_id: str,
    available: set[str] | frozenset[str] | None,
    max_inflight: int | None,
) -> tuple[list[ShardRef], set[str], Job | None]:
    """advance_job, the queues whose held shards it released (a caller about to release
    the same queue again need not: that would find no room) and the job row it locked."""
    job = _lock_job(session, job_id)
    if job is None or job.status in TERMINAL_JOB_STATES:
        return [], set(), job
    now = utcnow()
    nodes = [DagNode.from_dict(d) for d in job.dag]

    counts = _stage_counts(session, job_id)
    in_flight = counts.in_flight
    if counts.failed:
        # Nothing new starts; shards already queued or running finish (their outputs are kept
        # for a retry), then the job fails with the first failure's reason.
        if not in_flight:
            failed = session.scalars(
                select(StageRun)
                .where(StageRun.job_id == job_id, StageRun.state == StageState.FAILED)
                .order_by(StageRun.id)
                .limit(1)
            ).first()
            _fail_job(session, job, _failure_reason(failed), now)
        return [], set(), job

    done_counts = counts.done
    done = {n.stage for n in nodes if done_counts.get(n.stage, 0) >= n.shards}
    for node in nodes:
        if node.stage in ELASTIC_STAGES and node.stage in done:
            verdict = _extend_elastic(session, job, node, now)
            if isinstance(verdict, str):
                if not in_flight:
                    _fail_job(session, job, verdict, now)
                return [], set(), job
            if verdict:
                done.discard(node.stage)  # its new PENDING shards are released below
                counts.pending[node.stage] = counts.pending.get(node.stage, 0) + verdict
    if len(done) == len(nodes):
        job.status = JobState.SUCCEEDED
        job.finished_at = now
        job.error = None
        emit_job_finished(session, job=job)  # the outbox row commits with the terminal state
        return [], set(), job

    made_ready = 0
    queues: list[str] = []
    unavailable: StageRun | None = None
    for node in nodes:
        if node.stage in done or not all(dep in done for dep in node.after):
            continue
        if not counts.pending.get(node.stage):
            continue
        stage_available = available is None or node.stage in available
        if stage_available and not counts.unready.get(node.stage):
            # Every PENDING shard of it is ready already (held by the fairness cap): nothing to
            # mark; its queue is released below like a newly ready one.
            made_ready += counts.pending[node.stage]
            if str(node.queue) not in queues:
                queues.append(str(node.queue))
            continue
        pending = session.scalars(
            select(StageRun)
            .where(
                StageRun.job_id == job_id,
                StageRun.stage == node.stage,
                StageRun.state == StageState.PENDING,
            )
            .order_by(StageRun.shard)
        ).all()
        if not pending:
            continue
        if available is not None and node.stage not in available:
            reason = f"stage {node.stage} is not available"
            also = [n.stage for n in nodes if n.stage not in available and n.stage != node.stage]
            if also:
                reason += f" (nor are {', '.join(also)})"
            for row in pending:
                row.state, row.error, row.finished_at = StageState.FAILED, reason, now
            unavailable = unavailable or pending[0]
            continue  # stages that are available and ready still run (e.g. taskspec)
        for row in pending:
            row.ready_at = row.ready_at or now
        made_ready += len(pending)
        if str(node.queue) not in queues:
            queues.append(str(node.queue))
    if unavailable is not None and not made_ready and not in_flight:
        _fail_job(session, job, _failure_reason(unavailable), now)
        return [], set(), job
    session.flush()
    ready: list[ShardRef] = []
    for queue in queues:
        ready += release_held_shards(
            session, tenant_id=job.tenant_id, queue=queue, max_inflight=max_inflight
        )
    return ready, set(queues), job


def _extend_elastic(session: Session, job: Job, node: DagNode, now: datetime) -> int | str:
    """For an elastic stage whose shards all succeeded: add more PENDING (ready) shards when
    its accepted total is short of the target (returns how many: never more than the stage's
    initial shard count at once), 0 when it is met, or the reason the job fails (trial budget
    spent). The job's DAG records the new shard count and the initial one."""
    rows = session.scalars(
        select(StageRun).where(
            StageRun.job_id == job.id,
            StageRun.stage == node.stage,
            StageRun.state == StageState.SUCCEEDED,
        )
    ).all()
    accepted = sum(int((r.metrics or {}).get("accepted", 0)) for r in rows)
    trials = sum(int((r.metrics or {}).get("trials", 0)) for r in rows)
    generation = job.manifest.get("generation", {})
    target = int(generation.get("target_demos", 0)) or accepted
    verdict = augment_extension(
        target=target,
        shards=node.shards,
        accepted=accepted,
        trials=trials,
        trials_per_shard=augment_trials_per_shard(Generation.model_validate(generation)),
    )
    if isinstance(verdict, str) or verdict == 0:
        return verdict
    entry = next(d for d in job.dag if d["stage"] == node.stage)
    initial = int(entry.get("initial_shards", entry["shards"]))
    verdict = min(verdict, initial)  # the acceptance rate of few trials must not add millions
    grown = DagNode(node.stage, node.queue, node.after, node.shards + verdict)
    _insert_pending_shards(
        session, job_id=job.id, node=grown, dag=[], ready_at=now, first_shard=node.shards
    )
    job.dag = [
        {**d, "shards": grown.shards, "initial_shards": initial} if d["stage"] == node.stage else d
        for d in job.dag
    ]
    log.info(
        "job %s: %s accepted %d of %d trials (target %d); adding %d shard(s)",
        job.id,
        node.stage,
        accepted,
        trials,
        target,
        verdict,
    )
    return verdict


def _failure_reason(row: StageRun) -> str:
    error = row.error or "failed"
    if error.startswith(f"stage {row.stage} "):
        return error
    return f"stage {row.stage} shard {row.shard}: {error}"


@dataclass(frozen=True)
class Claim:
    outcome: Literal["run", "skip", "failed"]
    reason: str
    row_id: int
    attempt: int = 0
    # What running the shard needs from its row and its job (job_id, tenant_id, stage, shard,
    # dag, manifest, upload_key), when the claim read it already (claim_queued_shard).
    context: dict | None = None


def claim_shard(
    session: Session, *, stage_run_id: int, worker_id: str, lease_s: float, max_deliveries: int
) -> Claim:
    """Takes a shard for running. Duplicate deliveries of finished or live shards are skipped;
    a shard whose previous holders were lost `max_deliveries` times is FAILED. On Postgres the
    common case (a QUEUED shard of a live job) is one UPDATE ... RETURNING
    (claim_queued_shard); every other case takes the row lock and decides below."""
    if is_postgres(session):
        fast = claim_queued_shard(
            session,
            stage_run_id=stage_run_id,
            worker_id=worker_id,
            lease_s=lease_s,
            max_deliveries=max_deliveries,
        )
        if fast is not None:
            return fast
    query = select(StageRun).where(StageRun.id == stage_run_id)
    if is_postgres(session):
        query = query.with_for_update(key_share=True)
    row = session.scalar(query)
    if row is None:
        return Claim("skip", "unknown shard", stage_run_id)
    job = session.get(Job, row.job_id)
    now = utcnow()
    if job is None or job.status in TERMINAL_JOB_STATES:
        if row.state in (StageState.QUEUED, StageState.RUNNING, StageState.PENDING):
            row.state, row.finished_at = StageState.CANCELLED, now
            row.error = row.error or f"job is {job.status if job else 'gone'}"
        return Claim("skip", "job is finished", row.id)
    if row.state in TERMINAL_STAGE_STATES:
        return Claim("skip", f"shard already {row.state}", row.id)
    if row.state == StageState.PENDING:
        return Claim("skip", "shard is not ready", row.id)
    if row.state == StageState.RUNNING:
        lease_live = row.lease_expires_at is not None and row.lease_expires_at > now
        if lease_live and not _holder_is_dead(row.worker_id):
            return Claim("skip", f"shard is running on {row.worker_id}", row.id)
    lost = row.deliveries - row.transient_retries
    if lost >= max_deliveries:
        row.state, row.finished_at = StageState.FAILED, now
        row.error = (
            f"shard was delivered {row.deliveries} times and its worker was lost each time "
            f"(last on {row.worker_id}); giving up after {max_deliveries} deliveries"
        )
        return Claim("failed", row.error, row.id)
    row.deliveries += 1
    row.attempts += 1
    row.state = StageState.RUNNING
    row.worker_id = worker_id
    row.started_at = now
    row.lease_expires_at = now + timedelta(seconds=lease_s)
    row.error = None
    row.progress, row.progress_message, row.progress_at = None, None, None
    if job.status == JobState.QUEUED:
        job.status = JobState.RUNNING
    return Claim("run", "claimed", row.id, row.attempts)


def _expire_cached(session: Session, model, key) -> None:
    """A Core UPDATE changed this row behind the session: reload it on its next access."""
    cached = session.identity_map.get(session.identity_key(model, key))
    if cached is not None:
        session.expire(cached)


def claim_queued_shard(
    session: Session, *, stage_run_id: int, worker_id: str, lease_s: float, max_deliveries: int
) -> Claim | None:
    """claim_shard's common case in one statement (Postgres): a QUEUED shard of a job that is
    not finished, lost fewer than `max_deliveries` times, becomes RUNNING for `worker_id` with
    a new attempt and lease, and its job's fields come back with it. The row lock the UPDATE
    takes serialises it with a concurrent claim, completion or cancel exactly like the
    FOR NO KEY UPDATE of the general path: a second delivery waits, then finds the row RUNNING
    and matches nothing. None when the row is not such a shard (claim_shard decides then)."""
    stages, jobs = StageRun.__table__, Job.__table__
    now = utcnow()
    stmt = (
        update(stages)
        .where(
            stages.c.id == stage_run_id,
            stages.c.state == StageState.QUEUED,
            stages.c.deliveries - stages.c.transient_retries < max_deliveries,
            jobs.c.id == stages.c.job_id,
            jobs.c.status.not_in([str(s) for s in TERMINAL_JOB_STATES]),
        )
        .values(
            deliveries=stages.c.deliveries + 1,
            attempts=stages.c.attempts + 1,
            state=StageState.RUNNING,
            worker_id=worker_id,
            started_at=now,
            lease_expires_at=now + timedelta(seconds=lease_s),
            error=None,
            progress=None,
            progress_message=None,
            progress_at=None,
        )
        .returning(
            stages.c.attempts,
            stages.c.job_id,
            stages.c.stage,
            stages.c.shard,
            jobs.c.status,
            jobs.c.tenant_id,
            jobs.c.dag,
            jobs.c.manifest,
            jobs.c.upload_key,
        )
    )
    got = session.execute(stmt).one_or_none()
    if got is None:
        return None
    _expire_cached(session, StageRun, stage_run_id)
    if got.status == JobState.QUEUED:
        session.execute(
            update(jobs)
            .where(jobs.c.id == got.job_id, jobs.c.status == JobState.QUEUED)
            .values(status=JobState.RUNNING, updated_at=now)
        )
        _expire_cached(session, Job, got.job_id)
    context = {
        "job_id": got.job_id,
        "tenant_id": got.tenant_id,
        "stage": got.stage,
        "shard": got.shard,
        "dag": got.dag,
        "manifest": got.manifest,
        "upload_key": got.upload_key,
    }
    return Claim("run", "claimed", stage_run_id, got.attempts, context)


def _held_by(stage_run_id: int, worker_id: str, attempt: int | None):
    """WHERE clause: the RUNNING row held by worker_id (and by that attempt, when given)."""
    clause = (
        (StageRun.id == stage_run_id)
        & (StageRun.worker_id == worker_id)
        & (StageRun.state == StageState.RUNNING)
    )
    return clause if attempt is None else clause & (StageRun.attempts == attempt)


def renew_lease(
    session: Session,
    *,
    stage_run_id: int,
    worker_id: str,
    lease_s: float,
    attempt: int | None = None,
) -> bool:
    """Extends a running shard's lease; False when this worker (this attempt, when given) no
    longer holds it: cancelled, finished, or taken over after its lease ran out."""
    result = session.execute(
        update(StageRun)
        .where(_held_by(stage_run_id, worker_id, attempt))
        .values(lease_expires_at=utcnow() + timedelta(seconds=lease_s))
    )
    return result.rowcount == 1


PROGRESS_MESSAGE_MAX_CHARS = 500


def record_progress(
    session: Session,
    *,
    stage_run_id: int,
    worker_id: str,
    fraction: float,
    message: str,
    reported_at: datetime,
    attempt: int | None = None,
) -> bool:
    """Stores what a running shard last reported (fraction clamped to [0, 1]); only the worker
    holding the RUNNING row writes, so a lost worker cannot overwrite its successor's progress.
    False when this worker no longer holds it."""
    result = session.execute(
        update(StageRun)
        .where(_held_by(stage_run_id, worker_id, attempt))
        .values(
            progress=min(max(fraction, 0.0), 1.0) if math.isfinite(fraction) else 0.0,
            progress_message=message[:PROGRESS_MESSAGE_MAX_CHARS],
            progress_at=reported_at,
        )
    )
    return result.rowcount == 1


def _row_with_attempt_costs(
    session: Session, stage_run_id: int, attempt: int, costs: list[CostItem]
) -> StageRun:
    """The shard's row, after recording what this attempt cost (whatever its outcome)."""
    row = session.get(StageRun, stage_run_id)
    repo.add_costs(
        session, job_id=row.job_id, items=costs, stage=row.stage, shard=row.shard, attempt=attempt
    )
    return row


def _refusal(row: StageRun | None, worker_id: str, attempt: int) -> str | None:
    """Why (worker_id, attempt) no longer holds the shard; None when it does."""
    if row is None:
        return "the shard is gone"
    if row.state != StageState.RUNNING:
        return f"the shard is {row.state}" + (f" ({row.error})" if row.error else "")
    if row.attempts != attempt or row.worker_id != worker_id:
        return f"attempt {row.attempts} on {row.worker_id} took the shard over"
    return None


def lock_attempt(
    session: Session, *, stage_run_id: int, worker_id: str, attempt: int
) -> tuple[StageRun | None, str | None]:
    """Locks the shard's row until commit (Postgres: FOR UPDATE, so no claim can take it over
    meanwhile) and returns it with why (worker_id, attempt) may not complete it, or None when
    it may: the runner promotes the attempt's outputs under this lock, then completes the
    shard; keeping the row referenced saves complete_shard reading it again (the session only
    holds rows weakly)."""
    query = select(StageRun).where(StageRun.id == stage_run_id)
    if is_postgres(session):
        query = query.with_for_update()
    row = session.scalar(query)
    return row, _refusal(row, worker_id, attempt)


def attempt_refusal(
    session: Session, *, stage_run_id: int, worker_id: str, attempt: int
) -> str | None:
    """lock_attempt's refusal without the lock: what the lease keeper asks when a renewal fails."""
    return _refusal(session.get(StageRun, stage_run_id), worker_id, attempt)


def record_stopped_attempt(
    session: Session, *, stage_run_id: int, attempt: int, costs: list[CostItem]
) -> None:
    """An attempt that stopped because it lost the shard (cancel, take-over): its costs only."""
    _row_with_attempt_costs(session, stage_run_id, attempt, costs)


def complete_shard(
    session: Session,
    *,
    stage_run_id: int,
    worker_id: str,
    attempt: int,
    artifacts: list,
    metrics: dict,
    costs: list[CostItem],
    wall_s: float,
    cpu_s: float,
    available: set[str] | frozenset[str],
    max_inflight: int | None = None,
) -> list[ShardRef]:
    """Records a finished shard (outputs already promoted to its prefix) and advances the job.
    Fenced: only the attempt that holds the RUNNING row (same attempt number and worker) may
    complete it; a stale attempt's completion (its lease was lost and the shard taken over, or
    the job was cancelled) records its costs and changes nothing else."""
    row = _row_with_attempt_costs(session, stage_run_id, attempt, costs)
    if _refusal(row, worker_id, attempt) is not None:
        return []
    repo.record_artifacts(
        session, job_id=row.job_id, stage=row.stage, shard=row.shard, objects=artifacts
    )
    now = utcnow()
    row.state, row.finished_at = StageState.SUCCEEDED, now
    row.metrics, row.wall_s, row.cpu_s = metrics, wall_s, cpu_s
    row.lease_expires_at, row.error = None, None
    if row.stage == "publish":
        emit_dataset_published(session, row=row)
    return _advance_and_release(session, row, available, max_inflight)


def _advance_and_release(
    session: Session,
    row: StageRun,
    available: set[str] | frozenset[str],
    max_inflight: int | None,
) -> list[ShardRef]:
    """After a shard left its queue: advance its job, then hand its slot in the queue to the
    tenant's oldest held shard (of any of its jobs)."""
    refs, released, job = _advance(
        session, job_id=row.job_id, available=available, max_inflight=max_inflight
    )
    if job is None or row.queue in released:
        return refs
    more = release_held_shards(
        session, tenant_id=job.tenant_id, queue=row.queue, max_inflight=max_inflight
    )
    seen = {r.stage_run_id for r in refs}
    return refs + [r for r in more if r.stage_run_id not in seen]


def fail_shard(
    session: Session,
    *,
    stage_run_id: int,
    attempt: int,
    reason: str,
    costs: list[CostItem],
    wall_s: float,
    cpu_s: float,
    available: set[str] | frozenset[str],
    max_inflight: int | None = None,
) -> list[ShardRef]:
    row = _row_with_attempt_costs(session, stage_run_id, attempt, costs)
    if row.state != StageState.RUNNING or row.attempts != attempt:
        return []  # another worker holds a newer attempt; its outcome decides
    row.state, row.finished_at, row.error = StageState.FAILED, utcnow(), reason
    row.wall_s, row.cpu_s, row.lease_expires_at = wall_s, cpu_s, None
    return _advance_and_release(session, row, available, max_inflight)


def release_for_retry(
    session: Session,
    *,
    stage_run_id: int,
    attempt: int,
    reason: str,
    costs: list[CostItem],
    max_transient_retries: int,
    available: set[str] | frozenset[str],
) -> tuple[bool, int, list[ShardRef]]:
    """After a transient error: back to QUEUED for another try, or FAILED when retries are
    used up. Returns (will_retry, retry_number, shards to enqueue)."""
    row = _row_with_attempt_costs(session, stage_run_id, attempt, costs)
    if row.state != StageState.RUNNING or row.attempts != attempt:
        return False, 0, []
    if row.transient_retries >= max_transient_retries:
        row.state, row.finished_at = StageState.FAILED, utcnow()
        row.error = f"gave up after {row.transient_retries} retries: {reason}"
        return False, 0, _advance_and_release(session, row, available, None)
    row.transient_retries += 1
    row.state, row.error, row.lease_expires_at = StageState.QUEUED, reason, None
    row.enqueued_at = row.ready_at = utcnow()  # the reconciler's backoff starts again
    return True, row.transient_retries, [_ref(row)]


def cancel_job(session: Session, *, job: Job) -> None:
    if job.status in TERMINAL_JOB_STATES:
        return
    now = utcnow()
    job.status, job.finished_at, job.error = JobState.CANCELLED, now, "cancelled by user"
    session.execute(
        update(StageRun)
        .where(StageRun.job_id == job.id, StageRun.state.not_in(list(TERMINAL_STAGE_STATES)))
        .values(
            state=StageState.CANCELLED,
            finished_at=now,
            error="cancelled by user",
            lease_expires_at=None,
        )
    )


def retry_job(
    session: Session, *, job: Job, available: set[str] | frozenset[str]
) -> list[ShardRef]:
    """Re-runs failed and cancelled shards only; succeeded shards and their outputs stay."""
    if job.status not in (JobState.FAILED, JobState.CANCELLED):
        return []
    session.execute(
        update(StageRun)
        .where(
            StageRun.job_id == job.id, StageRun.state.in_([StageState.FAILED, StageState.CANCELLED])
        )
        .values(
            state=StageState.PENDING,
            error=None,
            deliveries=0,
            transient_retries=0,
            worker_id=None,
            lease_expires_at=None,
            finished_at=None,
            ready_at=None,
        )
    )
    job.status, job.error, job.finished_at = JobState.RUNNING, None, None
    session.flush()
    return advance_job(session, job_id=job.id, available=available)


def release_all_held_shards(
    session: Session, *, max_inflight: int | None = None, limit: int = 100
) -> list[ShardRef]:
    """The reconciler's pass over held shards: for each (tenant, queue) with held shards (at
    most `limit` pairs), releases what the cap allows; capacity freed by a cancelled job is
    reused here. Never more than max_inflight per tenant per queue."""
    pairs = session.execute(
        select(Job.tenant_id, StageRun.queue)
        .join(Job, Job.id == StageRun.job_id)
        .where(StageRun.state == StageState.PENDING, StageRun.ready_at.is_not(None))
        .group_by(Job.tenant_id, StageRun.queue)
        .limit(limit)
    ).all()
    refs: list[ShardRef] = []
    for tenant_id, queue in pairs:
        refs += release_held_shards(
            session, tenant_id=tenant_id, queue=queue, max_inflight=max_inflight
        )
    return refs


# Any constant, the same in every process: the key of the reconciler's advisory lock.
RECONCILER_LOCK_KEY = 0x445245414D5243  # "DREAMRC"
# The longest wait between two resends of one queued shard, in requeue_stale_queued_s units.
MAX_RESEND_BACKOFF = 16


def take_reconciler_lead(session: Session) -> bool:
    """True when this transaction is the one reconciler pass running now: Postgres
    (pg_try_advisory_xact_lock, released at commit); SQLite (embedded) has one process, so it
    always leads. Every worker runs a reconciler; only the leader's pass re-sends anything."""
    if not is_postgres(session):
        return True
    return bool(session.scalar(select(func.pg_try_advisory_xact_lock(RECONCILER_LOCK_KEY))))


def resend_due(row: StageRun, now: datetime, requeue_stale_queued_s: float) -> bool:
    """Backoff of a QUEUED shard's resends, doubling without a counter: the wait since its
    last send must reach the time it had waited when it was last sent (ready_at -> enqueued_at),
    at least requeue_stale_queued_s and at most MAX_RESEND_BACKOFF times that. Resends of a
    shard ready at t0 happen at t0 + R, + 2R, + 4R, ... (R = requeue_stale_queued_s)."""
    sent = _aware(row.enqueued_at)
    if sent is None:
        return True
    ready = _aware(row.ready_at) or sent
    waited = (sent - ready).total_seconds()
    backoff = min(max(waited, requeue_stale_queued_s), MAX_RESEND_BACKOFF * requeue_stale_queued_s)
    return (now - sent).total_seconds() >= backoff


def sweepable_staging(
    session: Session, keys: Sequence[str], *, finished_before: datetime
) -> list[str]:
    """Of staged attempt prefixes (attempts/{job}/{stage}/{shard}/{attempt}/, from `keys`), those
    no attempt can promote any more: the job is terminal since before `finished_before` (past
    any attempt's lease) and the attempt is not newer than the shard's last started one (a job
    retried meanwhile stages its new attempts under higher numbers, so they are never among
    them). What SIGKILLed attempts of failed or succeeded jobs leave behind (a cancel deletes
    its own job's at once)."""
    staged: dict[tuple[str, str, int], set[int]] = {}
    for parsed in filter(None, map(parse_staging_key, keys)):
        job, stage, shard, attempt = parsed
        staged.setdefault((job, stage, shard), set()).add(attempt)
    job_ids = {job for job, _, _ in staged}
    if not job_ids:
        return []
    rows = session.execute(
        select(StageRun.job_id, StageRun.stage, StageRun.shard, StageRun.attempts)
        .join(Job, Job.id == StageRun.job_id)
        .where(
            StageRun.job_id.in_(job_ids),
            Job.status.in_([str(s) for s in TERMINAL_JOB_STATES]),
            Job.finished_at < finished_before,
        )
    ).all()
    started = {(r.job_id, r.stage, r.shard): r.attempts for r in rows}
    return sorted(
        staging_prefix(job, stage, shard, attempt)
        for (job, stage, shard), attempts in staged.items()
        if (job, stage, shard) in started
        for attempt in attempts
        if attempt <= started[(job, stage, shard)]
    )


def _aware(value: datetime | None) -> datetime | None:
    """SQLite hands back naive datetimes (written as UTC)."""
    if value is None or value.tzinfo is not None:
        return value
    return value.replace(tzinfo=utcnow().tzinfo)


def find_stalled_shards(
    session: Session,
    *,
    requeue_stale_queued_s: float,
    max_inflight: int | None = None,
    in_broker: Callable[[Sequence[ShardRef]], set[int]] | None = None,
) -> list[ShardRef]:
    """Shards whose message may be lost: RUNNING with an expired lease (not re-sent since it
    expired) or QUEUED for longer than their resend backoff (resend_due), marked re-sent now;
    and held shards that the fairness cap now has room for (release_all_held_shards). A queued
    shard whose message `in_broker` still finds (ids of the refs asked about) is not re-sent:
    it is only marked checked. Call it from the reconciler leader (take_reconciler_lead)."""
    now = utcnow()
    stale_queued = now - timedelta(seconds=requeue_stale_queued_s)
    query = (
        select(StageRun)
        .where(
            (
                (StageRun.state == StageState.RUNNING)
                & (StageRun.lease_expires_at < now)
                & (
                    (StageRun.enqueued_at.is_(None))
                    | (StageRun.enqueued_at < StageRun.lease_expires_at)
                )
            )
            | ((StageRun.state == StageState.QUEUED) & (StageRun.enqueued_at < stale_queued))
        )
        .order_by(StageRun.enqueued_at, StageRun.id)  # the longest unchecked first
        .limit(500)
    )
    if is_postgres(session):
        query = query.with_for_update(skip_locked=True)
    rows = [
        r
        for r in session.scalars(query).all()
        if r.state == StageState.RUNNING or resend_due(r, now, requeue_stale_queued_s)
    ]
    queued = [_ref(r) for r in rows if r.state == StageState.QUEUED]
    waiting = in_broker(queued) if in_broker is not None and queued else set()
    for row in rows:
        row.enqueued_at = now
    resend = [_ref(r) for r in rows if r.id not in waiting]
    return resend + release_all_held_shards(session, max_inflight=max_inflight)
