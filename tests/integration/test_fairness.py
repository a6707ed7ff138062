"""Fairness and load (issue 18 acceptance) on the real Postgres, Redis and MinIO with three Celery
workers: 200 one-shard jobs submitted at once by 4 tenants all reach a terminal state with their
reasons and no row is lost, and the tenant whose single job is submitted last, behind a backlog
of the others, gets its shard running within one shard time (the per-tenant inflight cap keeps
the queue from being one FIFO of everyone's shards). The shards are the test-only debug stages
on the tamp queue (planning-only DAGs): the scheduling is what is measured, not the planner."""

from __future__ import annotations

import statistics
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor

from sqlalchemy import func, select

from services.core.dag import TERMINAL_JOB_STATES, TERMINAL_STAGE_STATES
from services.store import repo
from services.store.models import Job, StageRun
from services.workers.runner import build_runtime
from tests.integration.conftest import wait_for
from tests.integration.helpers import node, submit_dag

BUSY_JOBS = (67, 66, 66)  # three busy tenants; the fourth submits one job, last: 200 in all
FAIL_EVERY = 25  # every 25th busy job is refused by its stage, so failures carry a reason
SLEEP_S = "0.5"
WORKERS = 3


def _dag(k: int):
    return [node("debug_gate")] if k % FAIL_EVERY == FAIL_EVERY - 1 else [node("debug_sleep")]


def _rows(rt, job_ids: list[str]) -> list[StageRun]:
    with rt.session() as s:
        rows = list(s.scalars(select(StageRun).where(StageRun.job_id.in_(job_ids))).all())
        s.expunge_all()
        return rows


def _jobs(rt, job_ids: list[str]) -> list[Job]:
    with rt.session() as s:
        jobs = list(s.scalars(select(Job).where(Job.id.in_(job_ids))).all())
        s.expunge_all()
        return jobs


def test_200_jobs_of_4_tenants_finish_and_a_late_small_tenant_starts_within_one_shard(
    settings, workers, make_tenant, small_video
):
    rt = build_runtime(settings.model_copy(update={"max_inflight_shards": 1}))
    env = {"DEBUG_SLEEP_S": SLEEP_S, "DREAM_MAX_INFLIGHT_SHARDS": "1"}
    for i in range(WORKERS):
        workers.start("tamp", f"fair{i}", **env)
    busy, small = [make_tenant("busy") for _ in BUSY_JOBS], make_tenant("small")
    for tenant in (*busy, small):  # room for the load itself; quotas are tested elsewhere
        with rt.session() as s:
            repo.set_tenant_limits(s, tenant_id=tenant.tenant_id, running_jobs=500)

    def submit_many(tenant, n: int) -> list[str]:
        return [submit_dag(rt, tenant.tenant_id, small_video, _dag(k)) for k in range(n)]

    with ThreadPoolExecutor(len(busy)) as pool:  # at once: one submitter per tenant
        busy_ids = [
            job_id
            for ids in pool.map(submit_many, busy, BUSY_JOBS)
            for job_id in ids
        ]
    # Every worker is up and running shards before the last tenant arrives.
    wait_for(
        lambda: len({r.worker_id for r in _rows(rt, busy_ids) if r.started_at}) >= WORKERS,
        timeout=90,
        what="every worker to run a shard",
    )
    with rt.session() as s:
        backlog = s.scalar(
            select(func.count())
            .select_from(StageRun)
            .where(StageRun.job_id.in_(busy_ids), StageRun.started_at.is_(None))
        )
    assert backlog >= 50, f"only {backlog} busy shards were waiting: the check would be vacuous"
    small_id = submit_dag(rt, small.tenant_id, small_video, [node("debug_sleep")])

    all_ids = [*busy_ids, small_id]
    assert len(all_ids) == 200
    wait_for(
        lambda: all(j.status in TERMINAL_JOB_STATES for j in _jobs(rt, all_ids)),
        timeout=240,
        interval=1.0,
        what="all 200 jobs to finish",
    )
    jobs, rows = _jobs(rt, all_ids), _rows(rt, all_ids)
    # Terminal with reasons, nothing lost: one row per job, each finished, failures explained.
    assert len(jobs) == 200 and len(rows) == 200
    assert {r.job_id for r in rows} == set(all_ids)
    assert all(r.state in TERMINAL_STAGE_STATES and r.finished_at for r in rows)
    failed = [j for j in jobs if j.status == "failed"]
    assert len(failed) == sum(n // FAIL_EVERY for n in BUSY_JOBS)
    assert all("gate is closed" in (j.error or "") for j in failed)
    assert all(j.status == "succeeded" for j in jobs if j not in failed)

    # One shard time: the median gap between consecutive shard starts on one worker.
    starts = defaultdict(list)
    for r in rows:
        starts[r.worker_id].append(r.started_at)
    gaps = [
        (b - a).total_seconds()
        for times in starts.values()
        for a, b in zip(sorted(times), sorted(times)[1:], strict=False)
    ]
    shard_s = statistics.median(gaps)
    [small_job] = [j for j in jobs if j.id == small_id]
    [small_row] = [r for r in rows if r.job_id == small_id]
    waited_s = (small_row.started_at - small_job.created_at).total_seconds()
    print(f"fairness: backlog {backlog} shards, the 1-job tenant waited {waited_s:.2f} s, "
          f"one shard time {shard_s:.2f} s (median of {len(gaps)} gaps on {len(starts)} workers)")
    assert waited_s <= shard_s, (
        f"the 1-job tenant waited {waited_s:.2f} s for its shard behind {backlog} others' "
        f"shards; one shard time is {shard_s:.2f} s"
    )
