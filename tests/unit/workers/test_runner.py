"""Unit tests of the shard runner (services/workers/runner.py) and the embedded executor loop
with test-only stages registered here: success, permanent and transient errors, crashes,
unavailable stages, poison shards, and the machine costs recorded per attempt."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import select, update

from services.core.costs import CostItem
from services.core.dag import DagNode, Queue
from services.core.errors import StageError, StoreUnavailable
from services.core.manifest import parse_manifest
from services.store import repo
from services.store.models import Job, StageRun
from services.workers.executor import local_tenant_id, open_embedded, run_job_to_completion
from services.workers.orchestrator import ShardRef
from services.workers.registry import ShardContext, ShardOutcome, register_stage
from services.workers.runner import execute_shard, retry_backoff_s
from services.workers.submission import UploadedVideo, sha256_of_file, submit_job
from tests.factories.manifest import make_manifest


@register_stage("unit_ok", "writes one object naming its shard")
def _unit_ok(ctx: ShardContext) -> ShardOutcome:
    info = ctx.store.put_bytes(ctx.key("out.txt"), f"{ctx.stage}/{ctx.shard}".encode())
    ctx.progress(1.0, "done")
    return ShardOutcome(
        artifacts=[info],
        metrics={"shard": ctx.shard, "shards": ctx.shards, "attempt": ctx.attempt,
                 "instruction": ctx.manifest.instruction, "workdir_exists": ctx.workdir.is_dir()},
        costs=[CostItem("machine", "gpu", 0.25, "measured", "gpu")],
    )


@register_stage("unit_collect", "reads every unit_ok output")
def _unit_collect(ctx: ShardContext) -> ShardOutcome:
    keys = ctx.store.list(f"jobs/{ctx.job_id}/unit_ok/")
    text = ",".join(ctx.store.get_bytes(k).decode() for k in keys)
    return ShardOutcome(artifacts=[ctx.store.put_bytes(ctx.key("inputs.txt"), text.encode())])


@register_stage("unit_noisy", "prints from Python and from the C level, as native libraries do")
def _unit_noisy(ctx: ShardContext) -> ShardOutcome:
    import os
    import sys

    print(f"python stdout of shard {ctx.shard}")
    print("python stderr", file=sys.stderr)
    sys.stdout.flush()
    os.write(2, b"I20261217 glog-style line from native code\n")
    return ShardOutcome()


@register_stage("unit_fail")
def _unit_fail(ctx: ShardContext) -> ShardOutcome:
    raise StageError("no feasible grasp for blue_block")


@register_stage("unit_transient")
def _unit_transient(ctx: ShardContext) -> ShardOutcome:
    raise StoreUnavailable("object store refused the request")


@register_stage("unit_crash")
def _unit_crash(ctx: ShardContext) -> ShardOutcome:
    raise ZeroDivisionError("division by zero")


def node(stage: str, shards: int = 1, after: tuple[str, ...] = ()) -> DagNode:
    return DagNode(stage, Queue.TAMP, after, shards)


@pytest.fixture
def rt(tmp_path: Path):
    # built after the stages above are registered: rt.available is computed once
    return open_embedded(tmp_path / "rt", max_transient_retries=2, max_deliveries=3)


@pytest.fixture
def submit(small_video: Path):
    def submit_dag(rt, dag: list[DagNode]) -> tuple[str, list[ShardRef]]:
        enqueued: list[ShardRef] = []
        result = submit_job(
            rt, tenant_id=local_tenant_id(rt), manifest=parse_manifest(make_manifest()),
            video=UploadedVideo(small_video, small_video.name, small_video.stat().st_size,
                                sha256_of_file(small_video)),
            enqueue=enqueued.extend, dag=dag)
        return result.job_id, enqueued

    return submit_dag


def job_and_row(rt, job_id: str, rid: int) -> tuple[Job, StageRun]:
    with rt.session() as s:
        return s.get(Job, job_id), s.get(StageRun, rid)


def machine_costs_of(rt, job_id: str) -> list[tuple[str, str, int, str]]:
    with rt.session() as s:
        return sorted((c.stage, c.category, c.attempt, c.worker_kind)
                      for c in repo.list_costs(s, job_id=job_id) if c.kind == "machine")


def test_test_stages_are_available(rt):
    assert {"unit_ok", "unit_fail", "unit_transient", "unit_crash"} <= rt.available
    assert "ingest" in rt.available


def test_successful_shard_records_outputs_metrics_and_costs(rt, submit):
    job_id, [ref] = submit(rt, [node("unit_ok")])
    progress: list[tuple[float, str]] = []
    result = execute_shard(rt, ref.stage_run_id, worker_id="w1",
                           progress=lambda f, m: progress.append((f, m)))
    assert (result.outcome, result.ready) == ("succeeded", [])
    assert progress == [(1.0, "done")]
    job, row = job_and_row(rt, job_id, ref.stage_run_id)
    assert job.status == "succeeded"
    assert (row.state, row.attempts, row.worker_id) == ("succeeded", 1, "w1")
    assert row.metrics == {"shard": 0, "shards": 1, "attempt": 1,
                           "instruction": "put the blue block into the red bowl",
                           "workdir_exists": True}
    assert row.wall_s is not None and row.wall_s >= 0 and row.cpu_s is not None
    key = f"jobs/{job_id}/unit_ok/0/out.txt"
    assert rt.store.get_bytes(key) == b"unit_ok/0"
    with rt.session() as s:
        assert [a.key for a in repo.list_artifacts(s, job_id=job_id)] == [key]
    assert machine_costs_of(rt, job_id) == [
        ("unit_ok", "cpu", 1, "embedded"), ("unit_ok", "gpu", 1, "gpu"),
        ("unit_ok", "wall", 1, "embedded")]


def test_a_second_delivery_of_a_finished_shard_is_skipped(rt, submit):
    job_id, [ref] = submit(rt, [node("unit_ok"), node("unit_collect", after=("unit_ok",))])
    first = execute_shard(rt, ref.stage_run_id, worker_id="w1")
    assert [r.stage for r in first.ready] == ["unit_collect"]
    again = execute_shard(rt, ref.stage_run_id, worker_id="w2")
    assert (again.outcome, again.message, again.ready) == (
        "skipped", "shard already succeeded", [])
    assert len(machine_costs_of(rt, job_id)) == 3
    collect = execute_shard(rt, first.ready[0].stage_run_id, worker_id="w1")
    assert collect.outcome == "succeeded"
    again = execute_shard(rt, ref.stage_run_id, worker_id="w3")
    assert (again.outcome, again.message) == ("skipped", "job is finished")


def test_stage_error_fails_the_shard_and_the_job_with_its_message(rt, submit):
    job_id, [ref] = submit(rt, [node("unit_fail"), node("unit_ok", after=("unit_fail",))])
    result = execute_shard(rt, ref.stage_run_id, worker_id="w1")
    assert (result.outcome, result.message) == ("failed", "no feasible grasp for blue_block")
    job, row = job_and_row(rt, job_id, ref.stage_run_id)
    assert (row.state, row.error) == ("failed", "no feasible grasp for blue_block")
    assert (job.status, job.error) == (
        "failed", "stage unit_fail shard 0: no feasible grasp for blue_block")
    assert machine_costs_of(rt, job_id) == [
        ("unit_fail", "cpu", 1, "embedded"), ("unit_fail", "wall", 1, "embedded")]


def test_a_crash_fails_the_shard_with_the_exception_type(rt, submit):
    job_id, [ref] = submit(rt, [node("unit_crash")])
    result = execute_shard(rt, ref.stage_run_id, worker_id="w1")
    assert (result.outcome, result.message) == ("failed", "ZeroDivisionError: division by zero")
    assert job_and_row(rt, job_id, ref.stage_run_id)[0].status == "failed"


def test_transient_errors_retry_with_backoff_then_fail(rt, submit):
    job_id, [ref] = submit(rt, [node("unit_transient")])
    reason = "StoreUnavailable: object store refused the request"
    for retry_number in (1, 2):
        result = execute_shard(rt, ref.stage_run_id, worker_id="w1")
        assert (result.outcome, result.message) == ("retry", reason)
        assert result.retry_in_s == retry_backoff_s(retry_number) == 2.0 ** retry_number
        assert [r.stage_run_id for r in result.ready] == [ref.stage_run_id]
        job, row = job_and_row(rt, job_id, ref.stage_run_id)
        assert (row.state, row.transient_retries, row.error) == ("queued", retry_number, reason)
        assert row.lease_expires_at is None
        assert job.status == "running"
    result = execute_shard(rt, ref.stage_run_id, worker_id="w1")
    assert (result.outcome, result.message) == ("failed", reason)
    job, row = job_and_row(rt, job_id, ref.stage_run_id)
    assert (row.state, row.attempts, row.deliveries) == ("failed", 3, 3)
    assert row.error == f"gave up after 2 retries: {reason}"
    assert (job.status, job.error) == ("failed", f"stage unit_transient shard 0: {row.error}")
    assert machine_costs_of(rt, job_id) == sorted(
        ("unit_transient", category, attempt, "embedded")
        for attempt in (1, 2, 3) for category in ("cpu", "wall"))


def test_backoff_is_capped():
    assert [retry_backoff_s(n) for n in (0, 1, 5, 6, 20)] == [1.0, 2.0, 32.0, 60.0, 60.0]


def test_unavailable_root_stage_fails_the_job(rt, submit):
    job_id, [ref] = submit(rt, [node("unit_missing")])
    result = execute_shard(rt, ref.stage_run_id, worker_id="w1")
    assert (result.outcome, result.message) == ("failed", "stage unit_missing is not available")
    job, _ = job_and_row(rt, job_id, ref.stage_run_id)
    assert job.error == "stage unit_missing is not available"


def test_unavailable_downstream_stage_fails_the_job_when_it_becomes_ready(rt, submit):
    job_id, [ref] = submit(rt, [node("unit_ok"), node("unit_missing", after=("unit_ok",))])
    result = execute_shard(rt, ref.stage_run_id, worker_id="w1")
    assert (result.outcome, result.ready) == ("succeeded", [])
    job, _ = job_and_row(rt, job_id, ref.stage_run_id)
    assert (job.status, job.error) == ("failed", "stage unit_missing is not available")


def test_poisoned_shard_is_failed_without_running(rt, submit):
    job_id, [ref] = submit(rt, [node("unit_ok")])
    with rt.session() as s:  # three earlier holders were lost without a word
        s.execute(update(StageRun).where(StageRun.id == ref.stage_run_id)
                  .values(deliveries=3, worker_id="gone:1"))
    result = execute_shard(rt, ref.stage_run_id, worker_id="w1")
    assert result.outcome == "failed" and "delivered 3 times" in result.message
    job, row = job_and_row(rt, job_id, ref.stage_run_id)
    assert (row.state, row.attempts) == ("failed", 0)
    assert job.status == "failed" and "giving up after 3 deliveries" in job.error
    assert not rt.store.exists(f"jobs/{job_id}/unit_ok/0/out.txt")


def test_embedded_loop_runs_a_fan_in_dag_to_completion(rt, submit):
    job_id, ready = submit(rt, [node("unit_ok", shards=3),
                                node("unit_collect", after=("unit_ok",))])
    job = run_job_to_completion(rt, job_id, ready, show_progress=False)
    assert (job.status, job.error) == ("succeeded", None)
    text = rt.store.get_bytes(f"jobs/{job_id}/unit_collect/0/inputs.txt").decode()
    assert text == "unit_ok/0,unit_ok/1,unit_ok/2"
    with rt.session() as s:
        states = s.scalars(select(StageRun.state).where(StageRun.job_id == job_id)).all()
    assert states == ["succeeded"] * 4


def test_embedded_loop_sends_what_shards_print_to_their_log_files(rt, submit, tmp_path, capfd):
    job_id, ready = submit(rt, [node("unit_noisy", shards=2)])
    job = run_job_to_completion(rt, job_id, ready, show_progress=True, log_dir=tmp_path / "logs")
    assert job.status == "succeeded"
    out, err = capfd.readouterr()
    assert "glog-style" not in out + err and "python stdout" not in out + err
    assert "unit_noisy" in err  # the progress bar still reaches the terminal
    for shard in (0, 1):
        text = (tmp_path / "logs" / f"unit_noisy-{shard:03d}.log").read_text()
        assert f"python stdout of shard {shard}" in text
        assert "python stderr" in text and "glog-style line from native code" in text
