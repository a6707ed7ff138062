"""Embedded mode: the same DAG, orchestrator and stage adapters, in one process on SQLite and a
local directory, with a progress bar per stage."""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from services.core.manifest import WorkspaceManifest
from services.settings import Settings
from services.store import repo
from services.store.migrate import upgrade_database
from services.store.models import Job
from services.workers.job_report import job_public
from services.workers.runner import Runtime, build_runtime, execute_shard
from services.workers.submission import UploadedVideo, submit_job

log = logging.getLogger(__name__)

LOCAL_TENANT = "local"


def embedded_settings(workdir: Path, **overrides) -> Settings:
    workdir = Path(workdir).resolve()
    return Settings(
        database_url=f"sqlite:///{workdir / 'dream.db'}",
        store_dir=workdir / "store",
        s3_endpoint=None,
        reconcile_interval_s=0,
        **overrides,
    )


def open_embedded(workdir: Path, **overrides) -> Runtime:
    settings = embedded_settings(workdir, **overrides)
    Path(workdir).mkdir(parents=True, exist_ok=True)
    upgrade_database(settings.database_url)
    rt = build_runtime(settings, worker_kind="embedded")
    rt.store.ensure_ready()
    return rt


def local_tenant_id(rt: Runtime) -> str:
    with rt.session() as s:
        tenant = repo.get_tenant_by_name(s, name=LOCAL_TENANT) or repo.create_tenant(
            s, name=LOCAL_TENANT
        )
        return tenant.id


@dataclass
class EmbeddedRun:
    job_id: str
    status: str
    error: str | None
    workdir: Path
    store_dir: Path
    report: dict  # what GET /v1/jobs/{id} would return
    dataset_dir: Path | None = None  # the published LeRobot dataset, when the job made one


def run_job_to_completion(
    rt: Runtime, job_id: str, ready: list, *, show_progress: bool = True
) -> Job:
    """Runs every shard that becomes ready, in order, until the job stops moving."""
    with rt.session() as s:
        shards = {d["stage"]: int(d["shards"]) for d in s.get(Job, job_id).dag}
    bars: dict[str, tqdm] = {}  # one bar per stage, opened when its first shard runs

    def bar_for(stage: str) -> tqdm:
        if stage not in bars:
            for other in bars.values():
                other.refresh()
            bars[stage] = tqdm(
                total=shards.get(stage, 1),
                desc=f"{stage:<11}",
                leave=True,
                disable=not show_progress,
                unit="shard",
                dynamic_ncols=True,
            )
        return bars[stage]

    queue = deque(ready)
    try:
        while queue:
            ref = queue.popleft()
            bar = bar_for(ref.stage)

            def progress(fraction: float, message: str, bar=bar) -> None:
                bar.set_postfix_str(f"{message} {fraction:.0%}", refresh=True)

            result = execute_shard(rt, ref.stage_run_id, worker_id="embedded", progress=progress)
            if result.outcome == "retry":
                time.sleep(result.retry_in_s)
            elif result.outcome in ("succeeded", "failed"):
                bar.set_postfix_str("" if result.outcome == "succeeded" else "failed")
                bar.update(1)
            queue.extend(result.ready)
    finally:
        for bar in bars.values():
            bar.close()
    with rt.session() as s:
        return s.get(Job, job_id)


def run_embedded(
    video: Path,
    manifest: WorkspaceManifest,
    *,
    workdir: Path,
    show_progress: bool = True,
    stills: dict[str, bytes] | None = None,
) -> EmbeddedRun:
    rt = open_embedded(workdir)
    tenant_id = local_tenant_id(rt)
    ready: list = []
    video = Path(video)
    result = submit_job(
        rt,
        tenant_id=tenant_id,
        manifest=manifest,
        video=UploadedVideo.from_path(video),
        enqueue=ready.extend,
        stills=stills,
    )
    run_job_to_completion(rt, result.job_id, ready, show_progress=show_progress)

    with rt.session() as s:
        job = s.get(Job, result.job_id)
        report = job_public(job, repo.list_costs(s, job_id=job.id)).model_dump(mode="json")
    store_dir = rt.settings.store_dir.resolve()
    dataset_dir = store_dir / "datasets" / tenant_id / job.id
    return EmbeddedRun(
        job.id,
        job.status,
        job.error,
        Path(workdir).resolve(),
        store_dir,
        report,
        dataset_dir if (dataset_dir / "_dream_complete.json").is_file() else None,
    )
