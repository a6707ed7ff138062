"""The DAG under failure, with real worker processes: a worker SIGKILLed mid-shard, a poison
shard, a 50-way fan-in with a duplicate delivery, retry of failed shards only, and no half-made
job when the broker refuses the first message."""

from __future__ import annotations

import os
import signal
import time

import pytest
from sqlalchemy import func, select

from services.core.dag import Queue
from services.store.models import Artifact, Job
from services.workers.celery_app import enqueue
from services.workers.orchestrator import ShardRef
from tests.integration.conftest import wait_for
from tests.integration.helpers import job_finished, job_state, node, submit_dag


def test_killed_worker_shard_is_rerun_elsewhere(runtime, workers, make_tenant, small_video):
    tenant = make_tenant()
    dag = [node("debug_sleep", shards=2), node("debug_collect", after=("debug_sleep",))]
    env = {"DEBUG_SLEEP_S": "5", "DEBUG_COLLECT_FROM": "debug_sleep"}
    doomed = workers.start("tamp", "doomed", **env)
    job_id = submit_dag(runtime, tenant.tenant_id, small_video, dag)

    def running_on_doomed():  # the only worker so far, so a running shard is on it
        _, rows = job_state(runtime, job_id)
        return next((r for r in rows if r.state == "running"), None)

    victim = wait_for(running_on_doomed, timeout=60, what="a shard running on the doomed worker")
    time.sleep(1.0)  # well inside the 5 s shard
    os.killpg(doomed.pid, signal.SIGKILL)
    doomed.wait(timeout=10)
    workers.start("tamp", "rescuer", **env)

    job = wait_for(lambda: job_finished(runtime, job_id), timeout=120, what="job to finish")
    assert job.status == "succeeded", (job.error, workers.log_of("rescuer")[-3000:])
    _, rows = job_state(runtime, job_id)
    rerun = next(r for r in rows if r.id == victim.id)
    assert rerun.attempts == 2 and rerun.worker_id != victim.worker_id
    keys = runtime.store.list(f"jobs/{job_id}/debug_sleep/")
    assert keys == [f"jobs/{job_id}/debug_sleep/{k}/out.txt" for k in (0, 1)]
    with runtime.session() as s:
        arts = s.scalars(select(Artifact.key).where(Artifact.job_id == job_id)).all()
    assert sorted(arts) == sorted([*keys, f"jobs/{job_id}/debug_collect/0/inputs.txt"])
    assert len(runtime.store.list(f"jobs/{job_id}/debug_collect/0/runs/")) == 1


def test_poison_shard_fails_the_job_after_max_deliveries(
    runtime, workers, make_tenant, small_video
):
    tenant = make_tenant()
    workers.start("tamp", "victim")
    job_id = submit_dag(runtime, tenant.tenant_id, small_video, [node("debug_poison")])
    job = wait_for(lambda: job_finished(runtime, job_id), timeout=120, what="poisoned job")
    assert job.status == "failed"
    assert "delivered 3 times" in job.error and "debug_poison" in job.error
    _, [row] = job_state(runtime, job_id)
    assert row.state == "failed" and row.attempts == 3


def test_fan_in_of_50_shards_runs_once_despite_a_duplicate_delivery(
    runtime, workers, make_tenant, small_video
):
    tenant = make_tenant()
    dag = [node("debug_fanout", shards=50), node("debug_collect", after=("debug_fanout",))]
    job_id = submit_dag(runtime, tenant.tenant_id, small_video, dag)
    _, rows = job_state(runtime, job_id)
    dup = next(r for r in rows if r.stage == "debug_fanout" and r.shard == 17)
    enqueue(ShardRef(dup.id, job_id, dup.stage, dup.shard, Queue.TAMP.value))  # delivered twice
    workers.start("tamp", "fan1")
    workers.start("tamp", "fan2")
    job = wait_for(lambda: job_finished(runtime, job_id), timeout=180, what="fan-in job")
    assert job.status == "succeeded", job.error
    _, rows = job_state(runtime, job_id)
    collect = next(r for r in rows if r.stage == "debug_collect")
    assert collect.attempts == 1 and collect.metrics["inputs"] == 50
    assert len(runtime.store.list(f"jobs/{job_id}/debug_collect/0/runs/")) == 1
    assert all(r.attempts == 1 for r in rows), [
        (r.shard, r.attempts, r.deliveries, r.worker_id, r.error) for r in rows if r.attempts != 1
    ]
    enqueue(ShardRef(collect.id, job_id, collect.stage, 0, Queue.TAMP.value))  # late duplicate
    time.sleep(2)
    assert len(runtime.store.list(f"jobs/{job_id}/debug_collect/0/runs/")) == 1


def test_retry_reruns_failed_shards_only(api, runtime, workers, make_tenant, small_video):
    import httpx

    tenant = make_tenant()
    workers.start("ingest,tamp", "gatekeeper")
    dag = [node("ingest", queue=Queue.INGEST), node("debug_gate", after=("ingest",))]
    job_id = submit_dag(runtime, tenant.tenant_id, small_video, dag)
    job = wait_for(lambda: job_finished(runtime, job_id), timeout=90, what="gated job")
    assert job.status == "failed" and "gate is closed" in job.error
    runtime.store.put_bytes(f"jobs/{job_id}/gate/open", b"1")
    resp = httpx.post(f"{api.url}/v1/jobs/{job_id}/retry", headers=tenant.headers)
    assert resp.status_code == 200, resp.text
    job = wait_for(lambda: job_finished(runtime, job_id), timeout=90, what="retried job")
    assert job.status == "succeeded", job.error
    _, rows = job_state(runtime, job_id)
    attempts = {r.stage: r.attempts for r in rows}
    assert attempts == {"ingest": 1, "debug_gate": 2}
    assert (
        httpx.post(f"{api.url}/v1/jobs/{job_id}/retry", headers=tenant.headers).status_code == 409
    )


def test_job_needing_an_unbuilt_stage_fails_with_that_reason(
    runtime, workers, make_tenant, small_video
):
    """Every pipeline stage is registered now, so the DAG names one that is not."""
    tenant = make_tenant()
    workers.start("ingest,taskspec,render", "honest")
    from services.core.dag import DagNode, Queue
    from tests.integration.helpers import submit_dag as submit

    dag = [
        DagNode("ingest", Queue.INGEST, (), 1),
        DagNode("taskspec", Queue.TASKSPEC, ("ingest",), 1),
        DagNode("not_built_yet", Queue.RENDER, ("ingest",), 1),
        DagNode("after_it", Queue.RENDER, ("not_built_yet", "taskspec"), 1),
    ]
    job_id = submit(runtime, tenant.tenant_id, small_video, dag)
    job = wait_for(lambda: job_finished(runtime, job_id), timeout=90, what="job")
    assert job.status == "failed"
    assert job.error.startswith("stage not_built_yet is not available")
    _, rows = job_state(runtime, job_id)
    states = {r.stage: r.state for r in rows}
    assert states["ingest"] == "succeeded" and states["not_built_yet"] == "failed"
    assert states["taskspec"] == "succeeded"  # ran beside the unavailable stage
    assert states["after_it"] == "cancelled"


def test_broker_failure_leaves_no_job_and_no_upload(runtime, make_tenant, small_video):
    from services.core.manifest import parse_manifest
    from services.workers.submission import (
        BrokerUnavailable,
        UploadedVideo,
        sha256_of_file,
        submit_job,
    )
    from tests.factories.manifest import make_manifest

    tenant = make_tenant()

    def broken_broker(refs):
        raise ConnectionError("redis is down")

    with pytest.raises(BrokerUnavailable):
        submit_job(
            runtime,
            tenant_id=tenant.tenant_id,
            manifest=parse_manifest(make_manifest(until="ingest")),
            video=UploadedVideo(
                small_video, "v.mp4", small_video.stat().st_size, sha256_of_file(small_video)
            ),
            enqueue=broken_broker,
        )
    with runtime.session() as s:
        assert (
            s.scalar(select(func.count()).select_from(Job).where(Job.tenant_id == tenant.tenant_id))
            == 0
        )
    assert runtime.store.list(f"uploads/{tenant.tenant_id}/") == []
