"""Turning an upload into a job, shared by the API and the embedded executor: probe the video,
store it, create the job's rows, enqueue its roots -- all or nothing."""

from __future__ import annotations

import hashlib
import json
import logging
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import delete
from sqlalchemy.exc import IntegrityError

from services.core.costs import human_costs_at_submission
from services.core.dag import DagNode, plan_job_dag
from services.core.errors import InvalidInput, TransientError
from services.core.manifest import WorkspaceManifest
from services.reconstruction.frames import probe_video
from services.store import repo
from services.store.models import Job, new_id
from services.workers import orchestrator
from services.workers.orchestrator import ShardRef

log = logging.getLogger(__name__)


class IdempotencyConflict(InvalidInput):
    """The Idempotency-Key was used before with a different request body."""


class BrokerUnavailable(TransientError):
    """The message broker refused the job's first shards; nothing was kept."""


@dataclass(frozen=True)
class UploadedVideo:
    path: Path
    filename: str
    size: int
    sha256: str

    @classmethod
    def from_path(cls, path: Path) -> UploadedVideo:
        """A local file as an upload (embedded mode, tests): size and hash read from disk."""
        path = Path(path)
        return cls(path, path.name, path.stat().st_size, sha256_of_file(path))


@dataclass(frozen=True)
class SubmitResult:
    job_id: str
    created: bool


def request_fingerprint(manifest: WorkspaceManifest, video_sha256: str) -> str:
    canonical = json.dumps(manifest.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(f"{canonical}\n{video_sha256}".encode()).hexdigest()


def _safe_filename(name: str) -> str:
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name or "video").name).strip("._")
    return (cleaned or "video")[:100]


def sha256_of_file(path: Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as fh:
        while chunk := fh.read(1024 * 1024):
            digest.update(chunk)
    return digest.hexdigest()


def submit_job(
    rt,
    *,
    tenant_id: str,
    manifest: WorkspaceManifest,
    video: UploadedVideo,
    idempotency_key: str | None = None,
    enqueue: Callable[[list[ShardRef]], None],
    dag: list[DagNode] | None = None,
    stills: Mapping[str, bytes] | None = None,
) -> SubmitResult:
    """Creates a job from a validated manifest and a local video file (and optional
    deployment-camera stills: "fixed_still" / "wrist_still" -> PNG or JPEG bytes, stored
    next to the video as stills/<name>). Raises NotAVideoError, IdempotencyConflict,
    StorageError or BrokerUnavailable; on any failure nothing is kept."""
    fingerprint = request_fingerprint(manifest, video.sha256)
    if idempotency_key:
        existing = _idempotent_job(rt, tenant_id, idempotency_key, fingerprint)
        if existing:
            return SubmitResult(existing, created=False)

    probe = probe_video(video.path)
    job_id = new_id()
    nodes = dag if dag is not None else plan_job_dag(manifest.generation)
    upload_key = f"uploads/{tenant_id}/{job_id}/{_safe_filename(video.filename)}"
    rt.store.put_file(upload_key, video.path)
    try:
        for name, data in (stills or {}).items():
            rt.store.put_bytes(still_key(upload_key, name), data)
    except BaseException:
        _discard_upload(rt, upload_key)
        raise
    try:
        with rt.session() as s:
            _, ready = orchestrator.create_job(
                s,
                job_id=job_id,
                tenant_id=tenant_id,
                manifest=manifest.model_dump(mode="json"),
                dag=nodes,
                upload_key=upload_key,
                upload_filename=video.filename,
                upload_size=video.size,
                upload_sha256=video.sha256,
                video_probe=probe.to_dict(),
                human_costs=human_costs_at_submission(manifest, probe.duration_s),
            )
            if idempotency_key:
                repo.save_idempotency_key(
                    s,
                    tenant_id=tenant_id,
                    key=idempotency_key,
                    request_sha256=fingerprint,
                    job_id=job_id,
                )
    except IntegrityError:
        _discard_upload(rt, upload_key)
        existing = _idempotent_job(rt, tenant_id, idempotency_key or "", fingerprint)
        if existing:  # a concurrent request with the same key won the race
            return SubmitResult(existing, created=False)
        raise
    except BaseException:
        _discard_upload(rt, upload_key)
        raise

    try:
        enqueue(ready)
    except Exception as exc:
        _discard_job(rt, job_id, upload_key)
        raise BrokerUnavailable(f"message broker unavailable: {exc}") from exc
    return SubmitResult(job_id, created=True)


def _idempotent_job(rt, tenant_id: str, key: str, fingerprint: str) -> str | None:
    with rt.session() as s:
        record = repo.get_idempotency_key(s, tenant_id=tenant_id, key=key)
        if record is None:
            return None
        if record.request_sha256 != fingerprint:
            raise IdempotencyConflict(
                "Idempotency-Key was already used with a different request body",
                errors=[{"path": "headers.Idempotency-Key", "message": "reused with another body"}],
            )
        return record.job_id


def still_key(upload_key: str, name: str) -> str:
    """Where a job's deployment-camera still `name` ("fixed_still", "wrist_still") lives."""
    return f"{upload_key.rsplit('/', 1)[0]}/stills/{name}"


def _discard_upload(rt, key: str) -> None:
    try:
        rt.store.delete(key)
        rt.store.delete_prefix(f"{key.rsplit('/', 1)[0]}/stills/")
    except Exception as exc:  # the orphan stays; logged so an operator can remove it
        log.error("could not delete orphaned upload %s: %s", key, exc)


def _discard_job(rt, job_id: str, upload_key: str) -> None:
    try:
        with rt.session() as s:
            s.execute(delete(Job).where(Job.id == job_id))
    except Exception as exc:
        log.error("could not delete job %s after a broker failure: %s", job_id, exc)
    _discard_upload(rt, upload_key)
