"""The reconciler's staging sweep on the real Postgres and MinIO: what SIGKILLed attempts of
finished jobs left under attempts/{job}/ is deleted once the job has been terminal for longer
than any lease; a job still running, one that finished a moment ago and an attempt newer than
the shard's last started one (the job was retried meanwhile) keep theirs."""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path

from sqlalchemy import update

from services.core.dag import JobState, StageState
from services.core.manifest import parse_manifest
from services.store.models import Job, StageRun, utcnow
from services.workers import tasks
from services.workers.attempt_outputs import staging_prefix
from services.workers.submission import UploadedVideo, submit_job
from tests.factories.manifest import make_manifest
from tests.integration.helpers import node


def _unsent_job(rt, tenant_id: str, video: Path) -> str:
    return submit_job(
        rt,
        tenant_id=tenant_id,
        manifest=parse_manifest(make_manifest()),
        video=UploadedVideo.from_path(Path(video)),
        enqueue=lambda _refs: None,  # no worker is meant to run these shards
        dag=[node("debug_fanout", shards=1)],
    ).job_id


def _set(rt, job_id: str, status: str, finished_ago_s: float | None, attempts: int) -> None:
    finished = None if finished_ago_s is None else utcnow() - timedelta(seconds=finished_ago_s)
    state = StageState.RUNNING if status == JobState.RUNNING else StageState.FAILED
    with rt.session() as s:
        s.execute(update(Job).where(Job.id == job_id).values(status=status, finished_at=finished))
        s.execute(
            update(StageRun).where(StageRun.job_id == job_id).values(state=state, attempts=attempts)
        )


def _stage(rt, job_id: str, attempt: int) -> str:
    key = staging_prefix(job_id, "debug_fanout", 0, attempt) + "out/part.bin"
    rt.store.put_bytes(key, b"left behind")
    return key


def test_leftovers_of_finished_jobs_go_and_nothing_live_does(runtime, make_tenant, small_video):
    tenant = make_tenant("sweep")
    old, recent, running = (_unsent_job(runtime, tenant.tenant_id, small_video) for _ in "abc")
    lease = runtime.settings.lease_s
    _set(runtime, old, JobState.FAILED, 3 * lease, attempts=2)
    _set(runtime, recent, JobState.SUCCEEDED, 1.0, attempts=1)
    _set(runtime, running, JobState.RUNNING, None, attempts=1)
    doomed = [_stage(runtime, old, 1), _stage(runtime, old, 2)]
    kept = [
        _stage(runtime, old, 3),  # newer than the shard's last started attempt: a retry's
        _stage(runtime, recent, 1),  # terminal, but an attempt could still hold a lease
        _stage(runtime, running, 1),
    ]
    try:
        assert tasks.sweep_staging(runtime) >= 2  # other tests' finished jobs may add theirs
        assert [k for k in doomed if runtime.store.exists(k)] == []
        assert [k for k in kept if runtime.store.exists(k)] == kept
        tasks.sweep_staging(runtime)  # a second pass still leaves the live ones alone
        assert [k for k in kept if runtime.store.exists(k)] == kept
    finally:
        for job_id in (old, recent, running):
            runtime.store.delete_prefix(f"attempts/{job_id}/")
        _set(runtime, running, JobState.CANCELLED, 0.0, attempts=1)
