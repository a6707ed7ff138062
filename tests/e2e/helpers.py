"""Running one job through the embedded orchestrator (SQLite, local store, in-process)."""

from __future__ import annotations

from pathlib import Path

from services.core.dag import DagNode
from services.core.manifest import WorkspaceManifest
from services.workers.executor import local_tenant_id, open_embedded, run_job_to_completion
from services.workers.submission import UploadedVideo, submit_job


def run_embedded_job(
    root: Path,
    manifest: WorkspaceManifest,
    video: Path,
    dag: list[DagNode] | None = None,
    stills: dict[str, Path] | None = None,
):
    """(runtime, finished job) for `video` + `manifest` (+ deployment-camera `stills`:
    {"fixed_still": png, "wrist_still": png}) in a new embedded runtime at root; dag None
    plans the manifest's own DAG."""
    rt = open_embedded(root)
    ready: list = []
    result = submit_job(
        rt,
        tenant_id=local_tenant_id(rt),
        manifest=manifest,
        video=UploadedVideo.from_path(video),
        enqueue=ready.extend,
        dag=dag,
        stills={name: Path(path).read_bytes() for name, path in (stills or {}).items()},
    )
    return rt, run_job_to_completion(rt, result.job_id, ready, show_progress=False)
