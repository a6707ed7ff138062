"""Claims on Postgres: the one-statement claim of a QUEUED shard and the locked read it falls
back to decide exactly what they decided before (issue 20): a live holder keeps its shard, a
lost lease is taken over with a new attempt whose predecessor can no longer complete, the
delivery cap fails the shard, a finished job cancels it, and rows the session holds are
reloaded. No workers: the shards are claimed from the test."""

from __future__ import annotations

from datetime import timedelta

from services.core.manifest import parse_manifest
from services.store.models import Job, StageRun, utcnow
from services.workers import orchestrator as orch
from services.workers.submission import UploadedVideo, submit_job
from tests.factories.manifest import make_manifest
from tests.integration.helpers import node


def _claim(runtime, row_id: int, worker: str):
    with runtime.session() as s:
        return orch.claim_shard(
            s, stage_run_id=row_id, worker_id=worker, lease_s=60, max_deliveries=3
        )


def test_claims_keep_the_fence_on_both_paths(runtime, make_tenant, small_video):
    ready: list = []
    job_id = submit_job(
        runtime,
        tenant_id=make_tenant("claims").tenant_id,
        manifest=parse_manifest(make_manifest()),
        video=UploadedVideo.from_path(small_video),
        enqueue=ready.extend,  # nothing is sent: only this test claims
        dag=[node("debug_fanout", shards=3), node("debug_collect", after=("debug_fanout",))],
    ).job_id
    a, b, c = sorted(r.stage_run_id for r in ready)

    first = _claim(runtime, a, "w1")
    assert (first.outcome, first.attempt) == ("run", 1)
    assert first.context["job_id"] == job_id
    assert (first.context["stage"], first.context["shard"]) == ("debug_fanout", 0)
    assert [n["stage"] for n in first.context["dag"]] == ["debug_fanout", "debug_collect"]
    with runtime.session() as s:
        assert s.get(Job, job_id).status == "running"
        row = s.get(StageRun, a)
        assert (row.state, row.worker_id, row.attempts, row.deliveries) == ("running", "w1", 1, 1)
        assert row.lease_expires_at > utcnow() + timedelta(seconds=50)

    again = _claim(runtime, a, "w2")  # a duplicate delivery while w1's lease is live
    assert again.outcome == "skip" and "running on w1" in again.reason

    with runtime.session() as s:  # w1's lease runs out: w2 takes the shard over
        s.get(StageRun, a).lease_expires_at = utcnow() - timedelta(seconds=1)
    over = _claim(runtime, a, "w2")
    assert (over.outcome, over.attempt) == ("run", 2)
    with runtime.session() as s:  # the stale attempt's completion loses
        assert (
            orch.complete_shard(
                s,
                stage_run_id=a,
                worker_id="w1",
                attempt=1,
                artifacts=[],
                metrics={},
                costs=[],
                wall_s=0.1,
                cpu_s=0.1,
                available=runtime.available,
            )
            == []
        )
    with runtime.session() as s:
        row = s.get(StageRun, a)
        assert (row.state, row.worker_id, row.attempts) == ("running", "w2", 2)

    with runtime.session() as s:  # lost three times already: the next delivery fails it
        s.get(StageRun, b).deliveries = 3
    capped = _claim(runtime, b, "w1")
    assert capped.outcome == "failed"
    with runtime.session() as s:
        assert s.get(StageRun, b).state == "failed"

    with runtime.session() as s:  # a row the session holds is reloaded after the claim
        cached = s.get(StageRun, c)
        assert cached.state == "queued"
        claim = orch.claim_shard(s, stage_run_id=c, worker_id="w3", lease_s=60, max_deliveries=3)
        assert claim.outcome == "run"
        assert (cached.state, cached.worker_id) == ("running", "w3")

    with runtime.session() as s:
        orch.cancel_job(s, job=s.get(Job, job_id))
    with runtime.session() as s:
        s.get(StageRun, c).state = "queued"  # a message that outlived the cancel
    late = _claim(runtime, c, "w1")
    assert late.outcome == "skip" and late.reason == "job is finished"
    with runtime.session() as s:
        assert s.get(StageRun, c).state == "cancelled"
