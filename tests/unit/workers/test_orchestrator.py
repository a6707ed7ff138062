"""Unit tests of the orchestrator (services/workers/orchestrator.py) on an embedded runtime:
SQLite in tmp_path and a local object store, jobs with test-only DAGs, no broker."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import select, update

from services.core.costs import machine_costs
from services.core.dag import DagNode, Queue
from services.core.manifest import parse_manifest
from services.store import repo
from services.store.models import Job, StageRun, utcnow
from services.workers import orchestrator as orch
from services.workers.executor import local_tenant_id, open_embedded
from services.workers.orchestrator import ShardRef
from services.workers.submission import UploadedVideo, sha256_of_file, submit_job
from tests.factories.manifest import make_manifest

LEASE_S = 60.0


def node(stage: str, shards: int = 1, after: tuple[str, ...] = ()) -> DagNode:
    return DagNode(stage, Queue.TAMP, after, shards)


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
    """submit(rt, dag) -> (job_id, refs enqueued at creation), the way the API submits."""

    def submit_dag(rt, dag: list[DagNode], **generation) -> tuple[str, list[ShardRef]]:
        enqueued: list[ShardRef] = []
        result = submit_job(
            rt,
            tenant_id=local_tenant_id(rt),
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


def snapshot(rt, job_id: str) -> tuple[Job, dict[tuple[str, int], StageRun]]:
    with rt.session() as s:
        job = s.get(Job, job_id)
        rows = s.scalars(select(StageRun).where(StageRun.job_id == job_id)).all()
        return job, {(r.stage, r.shard): r for r in rows}


def row_id(rt, job_id: str, stage: str, shard: int = 0) -> int:
    return snapshot(rt, job_id)[1][(stage, shard)].id


def claim(
    s, rid: int, worker: str = "w1", *, max_deliveries: int = 3, lease_s: float = LEASE_S
) -> orch.Claim:
    return orch.claim_shard(
        s, stage_run_id=rid, worker_id=worker, lease_s=lease_s, max_deliveries=max_deliveries
    )


def current_attempt(s, rid: int) -> int:
    return s.get(StageRun, rid).attempts


def complete(
    s,
    rid: int,
    worker: str = "w1",
    available=frozenset({"a", "b", "c"}),
    attempt: int | None = None,
):
    attempt = current_attempt(s, rid) if attempt is None else attempt
    return orch.complete_shard(
        s,
        stage_run_id=rid,
        worker_id=worker,
        attempt=attempt,
        artifacts=[],
        metrics={},
        costs=machine_costs(1.0, 0.5, "cpu"),
        wall_s=1.0,
        cpu_s=0.5,
        available=available,
    )


def run_to_success(rt, rid: int, worker: str = "w1", available=frozenset({"a", "b", "c"})):
    with rt.session() as s:
        assert claim(s, rid, worker).outcome == "run"
    with rt.session() as s:
        return complete(s, rid, worker, available)


def held_row(s, rid: int) -> StageRun:
    """The row, kept referenced so that re-claims in this session see the aware datetimes
    written in it: rows read back from SQLite carry naive ones (see the xfail below)."""
    return s.get(StageRun, rid)


def expire_lease(row: StageRun) -> None:
    row.lease_expires_at = utcnow() - timedelta(seconds=1)


# --- creation ---------------------------------------------------------------------------------


def test_create_queues_roots_and_leaves_the_rest_pending(rt, submit):
    dag = [node("a", shards=2), node("c"), node("b", after=("a", "c"))]
    job_id, ready = submit(rt, dag)
    job, rows = snapshot(rt, job_id)
    assert job.status == "queued"
    assert {k: r.state for k, r in rows.items()} == {
        ("a", 0): "queued",
        ("a", 1): "queued",
        ("c", 0): "queued",
        ("b", 0): "pending",
    }
    assert sorted((r.stage, r.shard, r.queue) for r in ready) == [
        ("a", 0, "tamp"),
        ("a", 1, "tamp"),
        ("c", 0, "tamp"),
    ]
    assert {r.stage_run_id for r in ready} == {rows[k].id for k in [("a", 0), ("a", 1), ("c", 0)]}
    assert all(rows[k].enqueued_at is not None for k in [("a", 0), ("a", 1), ("c", 0)])
    assert rows[("b", 0)].enqueued_at is None
    assert [DagNode.from_dict(d) for d in job.dag] == dag


def test_create_records_human_costs_and_stores_the_upload(rt, submit, small_video):
    job_id, _ = submit(rt, [node("a")])
    job, _ = snapshot(rt, job_id)
    with rt.session() as s:
        costs = {(c.category, c.source): c.seconds for c in repo.list_costs(s, job_id=job_id)}
    assert costs == {
        ("capture", "measured"): pytest.approx(2.0, abs=0.1),
        ("calibration", "declared"): 120.0,
        ("task_specification", "declared"): 30.0,
    }
    assert job.upload_key == f"uploads/{job.tenant_id}/{job_id}/capture.mp4"
    assert rt.store.get_bytes(job.upload_key) == small_video.read_bytes()
    assert job.upload_sha256 == sha256_of_file(small_video)


# --- claiming ---------------------------------------------------------------------------------


def test_claim_moves_a_queued_shard_to_running(rt, submit):
    job_id, [ref] = submit(rt, [node("a"), node("b", after=("a",))])
    with rt.session() as s:
        result = claim(s, ref.stage_run_id, "host:1")
    assert result == orch.Claim("run", "claimed", ref.stage_run_id, 1)
    job, rows = snapshot(rt, job_id)
    row = rows[("a", 0)]
    assert (row.state, row.worker_id, row.attempts, row.deliveries) == ("running", "host:1", 1, 1)
    assert row.lease_expires_at - row.started_at == timedelta(seconds=LEASE_S)
    assert job.status == "running"


@pytest.mark.parametrize(
    ("rid", "reason"), [(None, "shard is not ready"), (10_000, "unknown shard")]
)
def test_claim_skips_pending_and_unknown_shards(rt, submit, rid, reason):
    job_id, _ = submit(rt, [node("a"), node("b", after=("a",))])
    rid = rid or row_id(rt, job_id, "b")
    with rt.session() as s:
        assert claim(s, rid) == orch.Claim("skip", reason, rid)
    assert snapshot(rt, job_id)[0].status == "queued"


def test_claim_skips_a_finished_shard(rt, submit):
    job_id, [ref] = submit(rt, [node("a"), node("b", after=("a",))])
    run_to_success(rt, ref.stage_run_id)
    with rt.session() as s:
        assert claim(s, ref.stage_run_id, "w2") == orch.Claim(
            "skip", "shard already succeeded", ref.stage_run_id
        )
    assert snapshot(rt, job_id)[1][("a", 0)].deliveries == 1


def test_duplicate_claim_of_a_live_shard_is_skipped(rt, submit):
    _, [ref] = submit(rt, [node("a")])
    with rt.session() as s:
        row = held_row(s, ref.stage_run_id)
        assert claim(s, ref.stage_run_id, "w1").outcome == "run"
        second = claim(s, ref.stage_run_id, "w2")
        assert (second.outcome, second.reason) == ("skip", "shard is running on w1")
        assert (row.worker_id, row.deliveries, row.attempts) == ("w1", 1, 1)


def test_claim_after_lease_expiry_takes_the_shard_over(rt, submit):
    _, [ref] = submit(rt, [node("a")])
    with rt.session() as s:
        claim(s, ref.stage_run_id, "w1")
        row = held_row(s, ref.stage_run_id)
        expire_lease(row)
        result = claim(s, ref.stage_run_id, "w2")
        assert (result.outcome, result.attempt) == ("run", 2)
        assert (row.worker_id, row.deliveries, row.attempts, row.state) == ("w2", 2, 2, "running")
        assert row.lease_expires_at > utcnow()


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


@pytest.mark.parametrize(
    ("holder_pid", "outcome"),
    [(_dead_pid, "run"), (os.getpid, "skip")],
    ids=["holder-dead", "holder-alive"],
)
def test_live_lease_of_a_dead_local_process_is_taken_over(rt, submit, holder_pid, outcome):
    _, [ref] = submit(rt, [node("a")])
    holder = f"{socket.gethostname()}:{holder_pid()}"
    with rt.session() as s:
        row = held_row(s, ref.stage_run_id)
        claim(s, ref.stage_run_id, holder)
        assert row.lease_expires_at > utcnow()
        assert claim(s, ref.stage_run_id, "w2").outcome == outcome


def test_poison_shard_fails_after_max_deliveries_lost_claims(rt, submit):
    job_id, [ref] = submit(rt, [node("a"), node("b", after=("a",))])
    with rt.session() as s:
        row = held_row(s, ref.stage_run_id)
        for n in range(3):
            assert claim(s, ref.stage_run_id, f"w{n}").outcome == "run"
            expire_lease(row)
        result = claim(s, ref.stage_run_id, "w3")
        assert result.outcome == "failed"
        assert "delivered 3 times" in result.reason and "last on w2" in result.reason
        assert (row.state, row.deliveries, row.attempts) == ("failed", 3, 3)
        assert orch.advance_job(s, job_id=job_id, available={"a", "b"}) == []
    job, rows = snapshot(rt, job_id)
    assert job.status == "failed"
    assert job.error.startswith("stage a shard 0: shard was delivered 3 times")
    assert rows[("b", 0)].state == "cancelled"


def test_transient_retries_do_not_count_as_lost_deliveries(rt, submit):
    _, [ref] = submit(rt, [node("a")])
    for _ in range(3):
        with rt.session() as s:
            assert claim(s, ref.stage_run_id, max_deliveries=1).outcome == "run"
        with rt.session() as s:
            will_retry, _, _ = orch.release_for_retry(
                s,
                stage_run_id=ref.stage_run_id,
                attempt=current_attempt(s, ref.stage_run_id),
                reason="db blip",
                costs=[],
                max_transient_retries=5,
                available={"a"},
            )
            assert will_retry
    with rt.session() as s:
        assert claim(s, ref.stage_run_id, max_deliveries=1).outcome == "run"


def test_reclaim_of_a_running_shard_in_a_new_session(rt, submit):
    _, [ref] = submit(rt, [node("a")])
    with rt.session() as s:
        claim(s, ref.stage_run_id, "w1")
    with rt.session() as s:
        assert claim(s, ref.stage_run_id, "w2").outcome == "skip"


# --- completion and fan-in --------------------------------------------------------------------


def test_fan_in_releases_downstream_once_after_every_upstream_shard(rt, submit):
    job_id, ready = submit(rt, [node("a", shards=3), node("b", after=("a",))])
    a0, a1, a2 = (r.stage_run_id for r in sorted(ready, key=lambda r: r.shard))
    assert run_to_success(rt, a0) == []
    assert run_to_success(rt, a1) == []
    assert snapshot(rt, job_id)[1][("b", 0)].state == "pending"
    [released] = run_to_success(rt, a2)
    job, rows = snapshot(rt, job_id)
    assert released == ShardRef(rows[("b", 0)].id, job_id, "b", 0, "tamp")
    assert rows[("b", 0)].state == "queued"
    with rt.session() as s:
        assert orch.advance_job(s, job_id=job_id, available={"a", "b"}) == []
        assert orch.advance_job(s, job_id=job_id, available={"a", "b"}) == []
    assert snapshot(rt, job_id)[1][("b", 0)].enqueued_at == rows[("b", 0)].enqueued_at
    assert job.status == "running"


def test_last_stage_succeeds_the_job(rt, submit):
    job_id, [ref] = submit(rt, [node("a"), node("b", after=("a",))])
    [b] = run_to_success(rt, ref.stage_run_id)
    assert run_to_success(rt, b.stage_run_id) == []
    job, rows = snapshot(rt, job_id)
    assert (job.status, job.error) == ("succeeded", None)
    assert job.finished_at is not None
    assert {r.state for r in rows.values()} == {"succeeded"}
    assert rows[("a", 0)].lease_expires_at is None
    with rt.session() as s:
        machine = [c for c in repo.list_costs(s, job_id=job_id) if c.kind == "machine"]
    assert sorted((c.stage, c.category, c.attempt) for c in machine) == [
        ("a", "cpu", 1),
        ("a", "wall", 1),
        ("b", "cpu", 1),
        ("b", "wall", 1),
    ]


def test_a_stale_workers_completion_is_refused_and_the_current_one_wins(rt, submit):
    # Issue 19 item 1: a completion is fenced by (attempt, worker); before, the stale worker's
    # completion was accepted because only the state was checked.
    job_id, [ref] = submit(rt, [node("a"), node("b", after=("a",))])
    with rt.session() as s:
        row = held_row(s, ref.stage_run_id)
        claim(s, ref.stage_run_id, "w1")
        expire_lease(row)
        assert claim(s, ref.stage_run_id, "w2").attempt == 2
    with rt.session() as s:
        assert complete(s, ref.stage_run_id, "w1", attempt=1) == []
    row = snapshot(rt, job_id)[1][("a", 0)]
    assert (row.state, row.worker_id, row.attempts) == ("running", "w2", 2)
    with rt.session() as s:
        _, refusal = orch.lock_attempt(s, stage_run_id=ref.stage_run_id, worker_id="w1", attempt=1)
    assert refusal == "attempt 2 on w2 took the shard over"
    with rt.session() as s:
        [b] = complete(s, ref.stage_run_id, "w2", attempt=2)
    assert b.stage == "b"
    assert snapshot(rt, job_id)[1][("a", 0)].state == "succeeded"
    with rt.session() as s:
        attempts = sorted(
            c.attempt for c in repo.list_costs(s, job_id=job_id) if c.category == "wall"
        )
    assert attempts == [1, 2]  # the refused attempt's costs are kept


def test_unavailable_downstream_stage_fails_the_job(rt, submit):
    job_id, [ref] = submit(rt, [node("a"), node("b", after=("a",)), node("c", after=("b",))])
    assert run_to_success(rt, ref.stage_run_id, available=frozenset({"a"})) == []
    job, rows = snapshot(rt, job_id)
    assert job.status == "failed"
    assert job.error == "stage b is not available (nor are c)"
    assert (rows[("b", 0)].state, rows[("b", 0)].error) == ("failed", job.error)
    assert (rows[("c", 0)].state, rows[("c", 0)].error) == ("cancelled", "job failed: " + job.error)


def test_failed_shard_fails_the_job_once_in_flight_shards_finish(rt, submit):
    job_id, ready = submit(rt, [node("a", shards=2), node("b", after=("a",))])
    a0, a1 = (r.stage_run_id for r in sorted(ready, key=lambda r: r.shard))
    with rt.session() as s:
        claim(s, a0)
        claim(s, a1, "w2")
    with rt.session() as s:
        assert (
            orch.fail_shard(
                s,
                stage_run_id=a0,
                attempt=current_attempt(s, a0),
                reason="no grasp",
                costs=[],
                wall_s=1.0,
                cpu_s=1.0,
                available={"a", "b"},
            )
            == []
        )
    job, rows = snapshot(rt, job_id)
    assert job.status == "running"  # a1 is still in flight: it may finish, for a retry
    assert rows[("b", 0)].state == "pending"
    with rt.session() as s:
        assert complete(s, a1, "w2", available={"a", "b"}) == []  # b never starts
    job, rows = snapshot(rt, job_id)
    assert (job.status, job.error) == ("failed", "stage a shard 0: no grasp")
    assert rows[("b", 0)].state == "cancelled"
    assert rows[("a", 1)].state == "succeeded"  # kept: a retry re-runs a0 only


# --- cancel and retry -------------------------------------------------------------------------


def test_cancel_marks_every_unfinished_shard_and_later_claims_skip(rt, submit):
    job_id, ready = submit(rt, [node("a", shards=3), node("b", after=("a",))])
    a0, a1, a2 = (r.stage_run_id for r in sorted(ready, key=lambda r: r.shard))
    run_to_success(rt, a0)
    with rt.session() as s:
        claim(s, a1)
    with rt.session() as s:
        orch.cancel_job(s, job=s.get(Job, job_id))
    job, rows = snapshot(rt, job_id)
    assert (job.status, job.error) == ("cancelled", "cancelled by user")
    assert {k: r.state for k, r in rows.items()} == {
        ("a", 0): "succeeded",
        ("a", 1): "cancelled",
        ("a", 2): "cancelled",
        ("b", 0): "cancelled",
    }
    assert rows[("a", 1)].lease_expires_at is None
    with rt.session() as s:
        assert claim(s, a2).reason == "job is finished"
        assert complete(s, a1) == []  # the worker of a1 reports after the cancel
        orch.cancel_job(s, job=s.get(Job, job_id))  # a second cancel changes nothing
    job2, rows2 = snapshot(rt, job_id)
    assert rows2[("a", 1)].state == "cancelled" and rows2[("a", 2)].attempts == 0
    assert job2.finished_at == job.finished_at


def test_retry_reruns_failed_and_cancelled_shards_only(rt, submit):
    job_id, ready = submit(rt, [node("a", shards=2), node("b", after=("a",))])
    a0, a1 = (r.stage_run_id for r in sorted(ready, key=lambda r: r.shard))
    run_to_success(rt, a0)
    with rt.session() as s:
        claim(s, a1)
    with rt.session() as s:
        orch.fail_shard(
            s,
            stage_run_id=a1,
            attempt=current_attempt(s, a1),
            reason="boom",
            costs=[],
            wall_s=0.0,
            cpu_s=0.0,
            available={"a", "b"},
        )
    assert snapshot(rt, job_id)[0].status == "failed"
    with rt.session() as s:
        ready = orch.retry_job(s, job=s.get(Job, job_id), available={"a", "b"})
    with rt.session() as s:  # a second retry while the first runs does nothing
        assert orch.retry_job(s, job=s.get(Job, job_id), available={"a", "b"}) == []
    assert [(r.stage, r.shard) for r in ready] == [("a", 1)]
    job, rows = snapshot(rt, job_id)
    assert (job.status, job.error, job.finished_at) == ("running", None, None)
    a0_row, a1_row, b_row = rows[("a", 0)], rows[("a", 1)], rows[("b", 0)]
    assert (a0_row.state, a0_row.attempts) == ("succeeded", 1)
    assert a0_row.finished_at is not None
    assert (a1_row.state, a1_row.error, a1_row.deliveries, a1_row.attempts) == (
        "queued",
        None,
        0,
        1,
    )
    assert (b_row.state, b_row.error) == ("pending", None)
    with rt.session() as s:
        assert claim(s, a1).attempt == 2  # attempts keep counting: cost entries stay unique
    with rt.session() as s:
        assert [r.stage for r in complete(s, a1)] == ["b"]


def test_retry_of_a_succeeded_job_does_nothing(rt, submit):
    job_id, [ref] = submit(rt, [node("a")])
    run_to_success(rt, ref.stage_run_id)
    with rt.session() as s:
        assert orch.retry_job(s, job=s.get(Job, job_id), available={"a"}) == []
    assert snapshot(rt, job_id)[0].status == "succeeded"


# --- reconciliation ---------------------------------------------------------------------------


def _stalled(rt) -> list[tuple[str, int]]:
    with rt.session() as s:
        refs = orch.find_stalled_shards(s, requeue_stale_queued_s=300)
    return [(r.stage, r.shard) for r in refs]


def test_find_stalled_picks_expired_leases_once_per_expiry(rt, submit):
    _, ready = submit(rt, [node("a", shards=2)])
    a0, a1 = (r.stage_run_id for r in sorted(ready, key=lambda r: r.shard))
    with rt.session() as s:
        claim(s, a0, "w1", lease_s=0.05)
        claim(s, a1, "w2")
    assert _stalled(rt) == []
    time.sleep(0.1)  # w1 is lost: its lease runs out
    assert _stalled(rt) == [("a", 0)]
    assert _stalled(rt) == []  # re-sent since the lease expired
    with rt.session() as s:
        assert not orch.renew_lease(s, stage_run_id=a0, worker_id="w2", lease_s=0.05)
        assert orch.renew_lease(s, stage_run_id=a0, worker_id="w1", lease_s=0.05)
    time.sleep(0.1)  # the renewed lease runs out
    assert _stalled(rt) == [("a", 0)]
    assert _stalled(rt) == []


def test_find_stalled_picks_old_queued_shards(rt, submit):
    _, ready = submit(rt, [node("a", shards=3), node("b", after=("a",))])
    a0, a1, _ = (r.stage_run_id for r in sorted(ready, key=lambda r: r.shard))
    with rt.session() as s:
        s.execute(
            update(StageRun)
            .where(StageRun.id.in_([a0, a1]))
            .values(enqueued_at=utcnow() - timedelta(seconds=301))
        )
    assert _stalled(rt) == [("a", 0), ("a", 1)]
    assert _stalled(rt) == []  # pending b is never re-sent; fresh a2 is not stale yet


def test_renew_lease_only_for_the_holder_of_a_running_shard(rt, submit):
    _, [ref] = submit(rt, [node("a")])
    with rt.session() as s:
        assert not orch.renew_lease(
            s, stage_run_id=ref.stage_run_id, worker_id="w1", lease_s=LEASE_S
        )  # still queued
        claim(s, ref.stage_run_id, "w1")
    with rt.session() as s:
        assert orch.renew_lease(
            s, stage_run_id=ref.stage_run_id, worker_id="w1", lease_s=2 * LEASE_S
        )
    with rt.session() as s:
        row = s.get(StageRun, ref.stage_run_id)
        assert row.lease_expires_at - row.started_at > timedelta(seconds=1.5 * LEASE_S)


# --- the elastic augment stage ---------------------------------------------------------------

ELASTIC = frozenset({"augment", "b"})


def finish_with(rt, rid: int, metrics: dict) -> list[ShardRef]:
    with rt.session() as s:
        assert claim(s, rid).outcome == "run"
    with rt.session() as s:
        return orch.complete_shard(
            s,
            stage_run_id=rid,
            worker_id="w1",
            attempt=current_attempt(s, rid),
            artifacts=[],
            metrics=metrics,
            costs=machine_costs(1.0, 0.5, "cpu"),
            wall_s=1.0,
            cpu_s=0.5,
            available=ELASTIC,
        )


def test_augment_gets_more_shards_until_the_target_is_accepted(rt, submit):
    dag = [node("augment"), node("b", after=("augment",))]
    job_id, ready = submit(rt, dag, target_demos=150)
    (first,) = ready
    added = finish_with(rt, first.stage_run_id, {"trials": 100, "accepted": 80})
    assert [(r.stage, r.shard) for r in added] == [("augment", 1)]
    job, rows = snapshot(rt, job_id)
    assert rows[("augment", 1)].state == "queued" and rows[("b", 0)].state == "pending"
    assert next(d for d in job.dag if d["stage"] == "augment")["shards"] == 2
    ready = finish_with(rt, added[0].stage_run_id, {"trials": 100, "accepted": 75})
    assert [(r.stage, r.shard) for r in ready] == [("b", 0)]


def test_augment_fails_the_job_when_the_trial_budget_is_spent(rt, submit):
    dag = [node("augment"), node("b", after=("augment",))]
    # 50 demos: 63 trials per shard (1.25 x target), a budget of 4 x 50 = 200 trials.
    job_id, ready = submit(rt, dag, target_demos=50)
    # Room for 137 more trials (three shards of 63), but an extension adds at most the
    # stage's initial shard count (1) at a time: one shard after each.
    added = finish_with(rt, ready[0].stage_run_id, {"trials": 63, "accepted": 3})
    for _ in range(2):
        assert [(r.stage, r.shard) for r in added] == [("augment", added[0].shard)]
        added = finish_with(rt, added[0].stage_run_id, {"trials": 63, "accepted": 3})
    assert len(added) == 1
    assert finish_with(rt, added[0].stage_run_id, {"trials": 63, "accepted": 3}) == []
    job, rows = snapshot(rt, job_id)
    assert job.status == "failed"
    assert job.error == (
        "augmentation accepted 12 of 252 trials (4.8%), fewer than the 50 demos asked for; "
        "the trial budget (200) is spent"
    )
    assert rows[("b", 0)].state == "cancelled"
