"""Embedded mode: the same DAG, orchestrator and stage adapters, in one process on SQLite and a
local directory, with a progress bar per stage; what native libraries print while a shard runs
(COLMAP's glog lines, pybullet's banner) goes to that shard's log file, not between the bars."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from collections import deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from tqdm import tqdm

from services.core.dag import DagNode
from services.core.manifest import WorkspaceManifest
from services.core.stdio import redirect_fd
from services.settings import Settings
from services.store import repo
from services.store.migrate import upgrade_database
from services.store.models import Job
from services.workers.job_report import job_public
from services.workers.runner import Runtime, build_runtime, execute_shard
from services.workers.submission import (
    UploadedObject,
    UploadedVideo,
    check_object_parts,
    submit_job,
)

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
    log_dir: Path | None = None  # one log file per shard: what it printed while it ran


@contextlib.contextmanager
def _terminal() -> Iterator[TextIO]:
    """A stream on the terminal's stderr that stays there while fd 2 is redirected."""
    sys.stderr.flush()
    stream = os.fdopen(os.dup(2), "w", buffering=1)
    try:
        yield stream
    finally:
        stream.close()


@contextlib.contextmanager
def _shard_log(log_dir: Path | None, stage: str, shard: int) -> Iterator[None]:
    """Everything the shard prints goes to log_dir/{stage}-{shard}.log for the block: fds 1 and
    2 (native code) and sys.stdout / sys.stderr (Python, wherever they point). Nothing is
    redirected without a log_dir."""
    if log_dir is None:
        yield
        return
    log_dir.mkdir(parents=True, exist_ok=True)
    with (
        (log_dir / f"{stage}-{shard:03d}.log").open("a", buffering=1) as log,
        redirect_fd(1, to=log.fileno()),
        redirect_fd(2, to=log.fileno()),
        contextlib.redirect_stdout(log),
        contextlib.redirect_stderr(log),
    ):
        yield


def run_job_to_completion(
    rt: Runtime,
    job_id: str,
    ready: list,
    *,
    show_progress: bool = True,
    log_dir: Path | None = None,
) -> Job:
    """Runs every shard that becomes ready, in order, until the job stops moving. With a
    `log_dir`, each shard's output goes to its log file there and only the bars reach the
    terminal."""
    with _terminal() as terminal:
        return _run_until_still(rt, job_id, ready, show_progress, log_dir, terminal)


def _run_until_still(rt, job_id, ready, show_progress, log_dir, terminal) -> Job:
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
                file=terminal,
            )
        return bars[stage]

    queue = deque(ready)
    try:
        while queue:
            ref = queue.popleft()
            bar = bar_for(ref.stage)

            def progress(fraction: float, message: str, bar=bar) -> None:
                bar.set_postfix_str(f"{message} {fraction:.0%}", refresh=True)

            with _shard_log(log_dir, ref.stage, ref.shard):
                result = execute_shard(
                    rt, ref.stage_run_id, worker_id="embedded", progress=progress
                )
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
    objects: Mapping[str, UploadedObject] | None = None,
    dag: list[DagNode] | None = None,
) -> EmbeddedRun:
    """Submits `video` with `manifest` (and optional stills, object parts "object_mesh.<name>"
    / "object_video.<name>" -> UploadedObject, a DAG other than the manifest's) to an embedded
    runtime in `workdir` and runs the job to its end in this process. The object parts are
    checked against the manifest and their limits first (InvalidInput naming the part)."""
    check_object_parts(manifest, objects or {})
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
        objects=objects,
        dag=dag,
    )
    log_dir = Path(workdir).resolve() / "logs"
    run_job_to_completion(rt, result.job_id, ready, show_progress=show_progress, log_dir=log_dir)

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
        log_dir,
    )
