"""Unit tests of tenant limits and fairness on an embedded runtime (SQLite, local store): the
cost-bomb manifest, per-job (422) and rate/concurrency (429) limits checked before anything is
stored, bounded elastic extensions, bulk stage inserts, and the per-tenant inflight cap."""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import event, func, select
from sqlalchemy.engine import Engine

from services.core.costs import CostItem, machine_costs
from services.core.dag import DagNode, Queue
from services.core.errors import ManifestError
from services.core.manifest import parse_manifest
from services.core.quotas import LimitExceeded, TenantLimits
from services.store import repo
from services.store.models import Job, StageRun, utcnow
from services.workers import orchestrator as orch
from services.workers.executor import local_tenant_id, open_embedded
from services.workers.submission import UploadedVideo, sha256_of_file, submit_job
from tests.factories.manifest import make_manifest

COST_BOMB = {"target_demos": 1_000_000, "source_demos": 10_000, "augment_trials_per_shard": 1}


def node(stage: str, shards: int = 1, after: tuple[str, ...] = (), queue=Queue.TAMP) -> DagNode:
    return DagNode(stage, queue, after, shards)


@pytest.fixture
def make_runtime(tmp_path: Path):
    def make(**overrides):
        return open_embedded(tmp_path / f"rt{len(list(tmp_path.iterdir()))}", **overrides)

    return make


@pytest.fixture
def rt(make_runtime):
    return make_runtime()


@pytest.fixture
def submit(small_video: Path):
    """submit(rt, dag, tenant_id=None, **generation) -> (job_id, refs enqueued at creation)."""

    def submit_dag(rt, dag=None, tenant_id=None, **generation):
        enqueued = []
        result = submit_job(
            rt,
            tenant_id=tenant_id or local_tenant_id(rt),
            manifest=parse_manifest(make_manifest(**generation)),
            video=UploadedVideo(
                small_video,
                small_video.name,
                small_video.stat().st_size,
                sha256_of_file(small_video),
            ),
            enqueue=enqueued.extend,
            dag=dag,
        )
        return result.job_id, enqueued

    return submit_dag


def stored(rt) -> tuple[int, int, list[str]]:
    """(jobs, stage rows, object keys under uploads/ and jobs/) in the runtime."""
    with rt.session() as s:
        jobs = s.scalar(select(func.count()).select_from(Job))
        rows = s.scalar(select(func.count()).select_from(StageRun))
    return jobs, rows, rt.store.list("uploads/") + rt.store.list("jobs/")


def set_limits(rt, tenant_id: str, **limits) -> None:
    with rt.session() as s:
        repo.set_tenant_limits(s, tenant_id=tenant_id, **limits)


def finish(rt, rid: int, metrics: dict | None = None, available=frozenset({"a", "b", "augment"})):
    """Claims and completes a shard with the runtime's inflight cap (as a worker would)."""
    with rt.session() as s:
        claim = orch.claim_shard(s, stage_run_id=rid, worker_id="w", lease_s=60, max_deliveries=3)
        assert claim.outcome == "run"
    with rt.session() as s:
        return orch.complete_shard(
            s,
            stage_run_id=rid,
            worker_id="w",
            attempt=claim.attempt,
            artifacts=[],
            metrics=metrics or {},
            costs=machine_costs(1.0, 0.5, "cpu"),
            wall_s=1.0,
            cpu_s=0.5,
            available=available,
            max_inflight=rt.settings.max_inflight_shards,
        )


# --- the manifest floor ------------------------------------------------------------------------


def test_the_cost_bomb_manifest_is_refused_with_the_path_of_the_trials_floor():
    with pytest.raises(ManifestError) as err:
        parse_manifest(make_manifest(**COST_BOMB))
    paths = [e["path"] for e in err.value.errors]
    assert paths == ["generation.augment_trials_per_shard"]
    assert "below the floor 20" in err.value.errors[0]["message"]


@pytest.mark.parametrize(
    ("target", "trials", "ok"), [(4, 2, True), (4, 1, False), (100, 19, False)]
)
def test_the_trials_floor_is_half_the_target_for_tiny_jobs(target, trials, ok):
    data = make_manifest(target_demos=target, augment_trials_per_shard=trials)
    if ok:
        assert parse_manifest(data).generation.augment_trials_per_shard == trials
    else:
        with pytest.raises(ManifestError):
            parse_manifest(data)


# --- per-job limits: 422, nothing stored -------------------------------------------------------


def test_a_million_demos_is_over_the_demos_limit_before_anything_is_stored(rt, submit):
    with pytest.raises(LimitExceeded) as err:
        submit(rt, None, target_demos=1_000_000, source_demos=10_000, augment_trials_per_shard=20)
    assert (err.value.status_code, err.value.limit) == (422, "demos_per_job")
    assert err.value.retry_after_s is None
    assert "demos_per_job limit exceeded: 1000000 > 100000" in err.value.message
    assert err.value.errors[0]["path"] == "limits.demos_per_job"
    assert stored(rt) == (0, 0, [])


def test_too_many_shards_in_one_job_is_422(rt, submit):
    set_limits(rt, local_tenant_id(rt), shards_per_job=10)
    with pytest.raises(LimitExceeded) as err:
        submit(rt, [node("a", shards=11)])
    assert (err.value.status_code, err.value.limit, err.value.value) == (422, "shards_per_job", 11)
    assert stored(rt) == (0, 0, [])
    submit(rt, [node("a", shards=10)])  # at the limit is allowed


# --- rate and concurrency limits: 429 with Retry-After ------------------------------------------


def test_running_jobs_over_the_limit_is_429_until_one_finishes(rt, submit):
    set_limits(rt, local_tenant_id(rt), running_jobs=1)
    _, ready = submit(rt, [node("a")])
    before = stored(rt)
    with pytest.raises(LimitExceeded) as err:
        submit(rt, [node("a")])
    assert (err.value.status_code, err.value.limit, err.value.retry_after_s) == (
        429,
        "running_jobs",
        60,
    )
    assert stored(rt) == before  # no second upload, no rows
    finish(rt, ready[0].stage_run_id)  # the first job succeeds: room again
    submit(rt, [node("a")])


def test_queued_shards_count_every_unstarted_shard_of_the_tenant(rt, submit):
    set_limits(rt, local_tenant_id(rt), queued_shards=5)
    submit(rt, [node("a", shards=2), node("b", shards=2, after=("a",))])
    with pytest.raises(LimitExceeded) as err:
        submit(rt, [node("a", shards=2)])
    assert (err.value.status_code, err.value.limit, err.value.value) == (429, "queued_shards", 6)


def test_machine_time_of_the_last_day_is_limited(rt, submit):
    set_limits(rt, local_tenant_id(rt), machine_s_per_day=100)
    job_id, _ = submit(rt, [node("a")])
    with rt.session() as s:
        repo.add_costs(s, job_id=job_id, items=[CostItem("machine", "cpu", 99.0, "measured")])
    submit(rt, [node("a")])  # 99 s used: still under
    with rt.session() as s:
        repo.add_costs(s, job_id=job_id, items=[CostItem("machine", "gpu", 2.0, "measured")])
    with pytest.raises(LimitExceeded) as err:
        submit(rt, [node("a")])
    assert (err.value.status_code, err.value.limit, err.value.retry_after_s) == (
        429,
        "machine_s_per_day",
        3600,
    )


def test_limits_of_one_tenant_do_not_touch_another(rt, submit):
    set_limits(rt, local_tenant_id(rt), running_jobs=1)
    with rt.session() as s:
        other = repo.create_tenant(s, name="other").id
    submit(rt, [node("a")])
    submit(rt, [node("a")], tenant_id=other)
    defaults = TenantLimits.defaults_from(rt.settings)
    with rt.session() as s:
        assert repo.tenant_limits(s, tenant_id=other, defaults=defaults, lock=True) == defaults
        mine = repo.tenant_limits(s, tenant_id=local_tenant_id(rt), defaults=defaults)
    assert mine.running_jobs == 1 and mine.demos_per_job == defaults.demos_per_job


# --- bounded elastic extension, bulk inserts ----------------------------------------------------


def test_an_elastic_extension_adds_at_most_the_initial_shard_count(rt, submit):
    dag = [node("augment", shards=2), node("b", after=("augment",))]
    job_id, ready = submit(rt, dag, target_demos=1000)
    finish(rt, ready[0].stage_run_id, {"trials": 100, "accepted": 0})
    added = finish(rt, ready[1].stage_run_id, {"trials": 100, "accepted": 0})
    # 1000 demos at a 5% floor rate would want ~200 shards; two (the initial count) are added.
    assert sorted((r.stage, r.shard) for r in added) == [("augment", 2), ("augment", 3)]
    with rt.session() as s:
        dag = {d["stage"]: d for d in s.get(Job, job_id).dag}
    assert (dag["augment"]["shards"], dag["augment"]["initial_shards"]) == (4, 2)


def test_stage_rows_are_inserted_in_one_statement(rt, submit):
    statements: list[tuple[str, bool]] = []

    def record(conn, cursor, statement, parameters, context, executemany):
        if statement.lstrip().upper().startswith("INSERT INTO STAGES"):
            statements.append((statement, executemany))

    event.listen(Engine, "before_cursor_execute", record)
    try:
        job_id, _ = submit(rt, [node("a", shards=3000), node("b", after=("a",))])
    finally:
        event.remove(Engine, "before_cursor_execute", record)
    assert len(statements) == 1 and statements[0][1] is True
    with rt.session() as s:
        count = s.scalar(select(func.count()).where(StageRun.job_id == job_id))
    assert count == 3001


# --- fairness: at most max_inflight_shards per tenant per queue --------------------------------


def test_a_small_job_behind_a_huge_one_of_another_tenant_is_queued_at_once(make_runtime, submit):
    rt = make_runtime(max_inflight_shards=3)
    job_a, ready_a = submit(rt, [node("a", shards=200)])
    assert len(ready_a) == 3  # the other 197 are held in the database, not in the broker
    with rt.session() as s:
        tenant_b = repo.create_tenant(s, name="small").id
    job_b, ready_b = submit(rt, [node("a")], tenant_id=tenant_b)
    assert [(r.job_id, r.stage, r.shard) for r in ready_b] == [(job_b, "a", 0)]
    with rt.session() as s:
        states = dict(
            s.execute(
                select(StageRun.state, func.count())
                .where(StageRun.job_id == job_a)
                .group_by(StageRun.state)
            ).all()
        )
        row_b = s.scalar(select(StageRun).where(StageRun.job_id == job_b))
    assert states == {"queued": 3, "pending": 197}
    assert row_b.state == "queued"


def test_held_shards_are_released_as_others_finish_in_ready_order(make_runtime, submit):
    rt = make_runtime(max_inflight_shards=2)
    job_1, ready_1 = submit(rt, [node("a", shards=3)])
    job_2, ready_2 = submit(rt, [node("a", shards=2)])  # same tenant: all held behind job 1
    assert len(ready_1) == 2 and ready_2 == []
    released = finish(rt, ready_1[0].stage_run_id)
    assert [(r.job_id, r.shard) for r in released] == [(job_1, 2)]
    released = finish(rt, ready_1[1].stage_run_id)
    assert [(r.job_id, r.shard) for r in released] == [(job_2, 0)]  # job 1 has none left


def test_the_reconciler_releases_held_shards_only_when_there_is_room(make_runtime, submit):
    rt = make_runtime(max_inflight_shards=2)
    job_1, _ = submit(rt, [node("a", shards=4)])
    with rt.session() as s:
        refs = orch.find_stalled_shards(s, requeue_stale_queued_s=300, max_inflight=2)
    assert refs == []  # two are in flight: nothing held is released early
    job_2, _ = submit(rt, [node("a", shards=2)])  # held: job 1 has the tenant's two slots
    with rt.session() as s:  # a cancelled job frees its slots; the reconciler uses them
        orch.cancel_job(s, job=s.get(Job, job_1))
    with rt.session() as s:
        refs = orch.release_all_held_shards(s, max_inflight=2)
    assert sorted((r.job_id, r.shard) for r in refs) == [(job_2, 0), (job_2, 1)]


def test_usage_counts_only_the_last_day(rt, submit):
    job_id, _ = submit(rt, [node("a")])
    with rt.session() as s:
        repo.add_costs(s, job_id=job_id, items=[CostItem("machine", "cpu", 50.0, "measured")])
    with rt.session() as s:
        now = repo.tenant_usage(s, tenant_id=local_tenant_id(rt), now=utcnow())
        later = repo.tenant_usage(
            s, tenant_id=local_tenant_id(rt), now=utcnow() + timedelta(days=1, seconds=1)
        )
    assert (now.running_jobs, now.queued_shards, now.machine_s_last_day) == (1, 1, 50.0)
    assert later.machine_s_last_day == 0.0


def test_a_ready_stage_beside_an_unavailable_one_is_still_released(make_runtime, submit):
    """Held rows of a job with a FAILED row (the unavailable stage) must still be released:
    they run, then the job fails with the unavailable stage's reason."""
    rt = make_runtime(max_inflight_shards=2)
    dag = [node("a"), node("b", after=("a",)), node("x", after=("a",))]
    job_id, ready = submit(rt, dag)
    released = finish(rt, ready[0].stage_run_id, available=frozenset({"a", "b"}))
    assert [(r.stage, r.shard) for r in released] == [("b", 0)]
    assert finish(rt, released[0].stage_run_id, available=frozenset({"a", "b"})) == []
    with rt.session() as s:
        job = s.get(Job, job_id)
        assert (job.status, job.error) == ("failed", "stage x is not available")
