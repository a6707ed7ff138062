"""Fenced shards on an embedded runtime (issue 19 items 1-3): a stale attempt's completion is
refused and its outputs never reach the shard's prefix; a cancel or a take-over stops the stage
through its progress callback; assemble refuses a missing render shard; the reconciler's
resend backoff and broker check."""

from __future__ import annotations

import threading
import time
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import select, update

from services.core.dag import DagNode, Queue
from services.core.errors import StageError
from services.core.manifest import parse_manifest
from services.store.models import Artifact, Job, StageRun, utcnow
from services.workers import orchestrator as orch
from services.workers.attempt_outputs import AttemptStore, promote, staging_prefix
from services.workers.executor import local_tenant_id, open_embedded
from services.workers.registry import ShardContext, ShardOutcome, register_stage
from services.workers.runner import execute_shard
from services.workers.submission import UploadedVideo, sha256_of_file, submit_job
from tests.factories.manifest import make_manifest

# A stage run by a test thread waits here until the test lets it finish (keyed by worker).
_GATES: dict[str, threading.Event] = {}
_STARTED: dict[str, threading.Event] = {}


@register_stage("fence_write", "writes files naming its worker; waits for its gate")
def _fence_write(ctx: ShardContext) -> ShardOutcome:
    worker = f"attempt{ctx.attempt}"
    _STARTED.setdefault(worker, threading.Event()).set()
    infos = [ctx.store.put_bytes(ctx.key("a.txt"), worker.encode())]
    _GATES.setdefault(worker, threading.Event()).wait(30)  # no progress: as if paused
    infos.append(ctx.store.put_bytes(ctx.key("b.txt"), worker.encode()))
    if worker == "attempt1":  # the first attempt also leaves a file the second one does not
        infos.append(ctx.store.put_bytes(ctx.key("only-first.txt"), b"1"))
    return ShardOutcome(artifacts=infos, metrics={"worker": worker})


@register_stage("fence_busy", "reports progress every 20 ms for up to 60 s, as a long stage does")
def _fence_busy(ctx: ShardContext) -> ShardOutcome:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        ctx.progress(0.1, "busy")
        time.sleep(0.02)
    return ShardOutcome(metrics={"finished": True})


@pytest.fixture
def rt(tmp_path: Path):
    return open_embedded(tmp_path / "rt", lease_s=1.5)


def _submit(rt, video: Path, dag: list[DagNode]) -> tuple[str, list]:
    refs: list = []
    result = submit_job(
        rt,
        tenant_id=local_tenant_id(rt),
        manifest=parse_manifest(make_manifest()),
        video=UploadedVideo(video, video.name, video.stat().st_size, sha256_of_file(video)),
        enqueue=refs.extend,
        dag=dag,
    )
    return result.job_id, refs


def _node(stage: str, shards: int = 1, after: tuple[str, ...] = ()) -> DagNode:
    return DagNode(stage, Queue.TAMP, after, shards)


def _run_in_thread(rt, rid: int, worker: str) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def target() -> None:
        started = time.monotonic()
        out["result"] = execute_shard(rt, rid, worker_id=worker)
        out["ended"], out["took_s"] = time.monotonic(), time.monotonic() - started

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, out


def _wait(event: threading.Event, what: str) -> None:
    assert event.wait(30), f"timed out waiting for {what}"


def test_stale_attempt_is_refused_and_its_outputs_never_mix(tmp_path, small_video):
    # A long lease: the first attempt's keeper does not tick during the test, as if its
    # process were paused (SIGSTOP) past its lease.
    rt = open_embedded(tmp_path / "rt", lease_s=60)
    job_id, [ref] = _submit(rt, small_video, [_node("fence_write")])
    rid = ref.stage_run_id
    for name in ("attempt1", "attempt2"):
        _GATES[name], _STARTED[name] = threading.Event(), threading.Event()
    first, first_out = _run_in_thread(rt, rid, "w1")
    _wait(_STARTED["attempt1"], "attempt 1 to start")
    # w1's lease runs out and w2 takes the shard over (what the reconciler's resend leads to)
    with rt.session() as s:
        s.execute(
            update(StageRun)
            .where(StageRun.id == rid)
            .values(lease_expires_at=utcnow() - timedelta(seconds=1))
        )
    second, second_out = _run_in_thread(rt, rid, "w2")
    _wait(_STARTED["attempt2"], "attempt 2 to start")
    _GATES["attempt2"].set()
    second.join(30)
    assert second_out["result"].outcome == "succeeded"
    # w1 resumes and finishes its work (with a file attempt 2 did not write): its completion
    # is refused and nothing of it reaches the shard's prefix.
    _GATES["attempt1"].set()
    first.join(30)
    assert first_out["result"].outcome == "refused", first_out["result"]
    assert first_out["result"].message == "the shard is succeeded"
    prefix = f"jobs/{job_id}/fence_write/0/"
    keys = rt.store.list(prefix)
    assert keys == [prefix + "a.txt", prefix + "b.txt"]
    assert {rt.store.get_bytes(k) for k in keys} == {b"attempt2"}
    assert rt.store.list(f"attempts/{job_id}/") == []  # both attempts' staging is gone
    with rt.session() as s:
        row = s.get(StageRun, rid)
        arts = sorted(s.scalars(select(Artifact.key).where(Artifact.job_id == job_id)).all())
        job = s.get(Job, job_id)
    assert (row.state, row.worker_id, row.attempts) == ("succeeded", "w2", 2)
    assert row.metrics == {"worker": "attempt2"}
    assert arts == keys
    assert job.status == "succeeded"


def test_cancel_stops_a_running_shard_through_its_progress_callback(rt, small_video):
    job_id, [ref] = _submit(rt, small_video, [_node("fence_busy")])
    thread, out = _run_in_thread(rt, ref.stage_run_id, "w1")

    def running() -> bool:
        with rt.session() as s:
            return s.get(StageRun, ref.stage_run_id).state == "running"

    deadline = time.monotonic() + 30
    while not running() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    with rt.session() as s:
        orch.cancel_job(s, job=s.get(Job, job_id))
    cancelled_at = time.monotonic()
    thread.join(30)
    assert not thread.is_alive()
    result = out["result"]
    assert result.outcome == "stopped" and "cancelled" in result.message
    stopped_after = out["ended"] - cancelled_at
    print(f"cancel -> shard stopped: {stopped_after:.2f} s (lease_s / 3 = 0.5 s)")
    assert stopped_after < 30  # the stage alone would run for 60 s
    with rt.session() as s:
        row = s.get(StageRun, ref.stage_run_id)
    assert row.state == "cancelled" and row.metrics == {}


def test_a_shard_taken_over_stops_its_first_attempt(rt, small_video):
    _, [ref] = _submit(rt, small_video, [_node("fence_busy")])
    thread, out = _run_in_thread(rt, ref.stage_run_id, "w1")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        with rt.session() as s:
            row = s.get(StageRun, ref.stage_run_id)
            if row.state == "running":
                row.lease_expires_at = utcnow() - timedelta(seconds=1)
                break
        time.sleep(0.05)
    with rt.session() as s:
        claim = orch.claim_shard(
            s, stage_run_id=ref.stage_run_id, worker_id="w2", lease_s=60, max_deliveries=3
        )
    assert claim.outcome == "run" and claim.attempt == 2
    thread.join(30)
    assert out["result"].outcome == "stopped"
    assert out["result"].message == "attempt 2 on w2 took the shard over"


def test_attempt_store_redirects_only_the_shards_own_keys(tmp_path):
    rt = open_embedded(tmp_path / "rt")
    own, staging = "jobs/j/s/0/", staging_prefix("j", "s", 0, 3)
    assert staging == "attempts/j/s/0/3/"
    rt.store.put_bytes("jobs/j/up/0/in.txt", b"input")
    rt.store.put_bytes(own + "old.txt", b"from a run before")
    view = AttemptStore(rt.store, own, staging)
    info = view.put_bytes(own + "x/out.txt", b"new")
    assert info.key == own + "x/out.txt"
    assert rt.store.list(staging) == [staging + "x/out.txt"]
    assert view.list(own) == [own + "x/out.txt"]  # the attempt sees its own outputs only
    assert view.get_bytes("jobs/j/up/0/in.txt") == b"input"  # inputs pass through
    assert promote(rt.store, staging, own) == 1
    assert rt.store.list(own) == [own + "x/out.txt"]
    assert rt.store.get_bytes(own + "x/out.txt") == b"new"


def test_assemble_refuses_a_missing_render_shard(tmp_path):
    from services.workers.stages.assemble import run_assemble

    rt = open_embedded(tmp_path / "rt")
    rt.store.put_bytes("jobs/j/render/0/dataset/meta/info.json", b"{}")
    rt.store.put_bytes("jobs/j/render/2/dataset/meta/info.json", b"{}")
    ctx = ShardContext(
        job_id="j",
        tenant_id="t",
        stage="assemble",
        shard=0,
        shards=1,
        attempt=1,
        manifest=parse_manifest(make_manifest()),
        upload_key="uploads/x",
        store=rt.store,
        workdir=tmp_path / "work",
        stage_shards={"render": 3, "assemble": 1},
    )
    with pytest.raises(StageError, match="render shard 1 of 3 left no dataset"):
        run_assemble(ctx)


# --- reconciliation backoff -----------------------------------------------------------------


def _queued_row(ready_s_ago: float, sent_s_ago: float) -> StageRun:
    now = utcnow()
    return StageRun(
        state="queued",
        ready_at=now - timedelta(seconds=ready_s_ago),
        enqueued_at=now - timedelta(seconds=sent_s_ago),
    )


@pytest.mark.parametrize(
    ("ready_s_ago", "sent_s_ago", "due"),
    [
        (300, 300, True),  # sent when ready, R = 300 s ago: the first resend
        (300, 299, False),
        (600, 300, True),  # re-sent once (at R), R later: the second resend is due at 2R
        (900, 300, False),  # re-sent at 2R: the third waits 2R
        (1200, 600, True),
        (100_000, 16 * 300, True),  # the backoff is capped at 16 R
    ],
)
def test_resend_backoff_doubles(ready_s_ago, sent_s_ago, due):
    assert orch.resend_due(_queued_row(ready_s_ago, sent_s_ago), utcnow(), 300) is due


def test_reconciler_resends_only_what_the_broker_does_not_hold(rt, small_video):
    _, refs = _submit(rt, small_video, [_node("fence_busy", shards=4)])
    ids = sorted(r.stage_run_id for r in refs)
    with rt.session() as s:
        s.execute(
            update(StageRun)
            .where(StageRun.id.in_(ids))
            .values(enqueued_at=utcnow() - timedelta(seconds=301))
        )
    asked: list[int] = []

    def in_broker(queued):
        asked.extend(r.stage_run_id for r in queued)
        return set(ids[:2])  # the first two still wait in their queue

    with rt.session() as s:
        assert orch.take_reconciler_lead(s)
        resent = orch.find_stalled_shards(s, requeue_stale_queued_s=300, in_broker=in_broker)
    assert sorted(asked) == ids
    assert sorted(r.stage_run_id for r in resent) == ids[2:]
    with rt.session() as s:  # within the backoff period: nothing again
        assert orch.find_stalled_shards(s, requeue_stale_queued_s=300, in_broker=in_broker) == []
