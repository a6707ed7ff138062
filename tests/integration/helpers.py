"""Helpers of the integration tests: jobs with test-only DAGs, submitted the way the API does."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx
from sqlalchemy import select

from services.core.dag import DagNode, Queue
from services.core.manifest import parse_manifest
from services.store.models import Job, StageRun
from services.workers.celery_app import enqueue
from services.workers.submission import UploadedVideo, submit_job
from tests.factories.manifest import make_manifest
from tests.integration.conftest import ROOT, child_env


def enqueue_strict(refs) -> None:
    for ref in refs:
        enqueue(ref)


def submit_dag(rt, tenant_id: str, video: Path, dag: list[DagNode], **generation) -> str:
    manifest = parse_manifest(make_manifest(**generation))
    video = Path(video)
    result = submit_job(
        rt,
        tenant_id=tenant_id,
        manifest=manifest,
        video=UploadedVideo.from_path(video),
        enqueue=enqueue_strict,
        dag=dag,
    )
    return result.job_id


def node(
    stage: str, shards: int = 1, after: tuple[str, ...] = (), queue: Queue = Queue.TAMP
) -> DagNode:
    return DagNode(stage, queue, after, shards)


def job_state(rt, job_id: str) -> tuple[Job, list[StageRun]]:
    with rt.session() as s:
        job = s.get(Job, job_id)
        rows = list(
            s.scalars(
                select(StageRun)
                .where(StageRun.job_id == job_id)
                .order_by(StageRun.stage, StageRun.shard)
            ).all()
        )
        return job, rows


def job_finished(rt, job_id: str):
    job, _ = job_state(rt, job_id)
    return job if job.status in ("succeeded", "failed", "cancelled") else None


def post_raw_upload(
    api, tenant, data: bytes, filename: str, timeout: float = 120
) -> httpx.Response:
    """POST /v1/uploads with the file as the raw body, as `curl --data-binary` sends it."""
    return httpx.post(
        f"{api.url}/v1/uploads",
        params={"filename": filename},
        content=data,
        headers={**tenant.headers, "Content-Type": "application/octet-stream"},
        timeout=timeout,
    )


def run_dream(*args: str, timeout: float = 240, **env: str) -> subprocess.CompletedProcess:
    """`dream ARGS...` in a child process with the suite's environment (plus `env`), output
    captured."""
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        env=child_env(**env),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
