"""/v1/jobs: submit (multipart video + manifest), list, inspect, cancel, retry, artifacts."""

from __future__ import annotations

import json
import logging
from datetime import UTC, datetime, timedelta
from typing import Annotated

from fastapi import APIRouter, Header, HTTPException, Query, Request, Response, status
from starlette.concurrency import run_in_threadpool

from services.api.deps import RuntimeDep, TenantDep
from services.api.metrics import JOBS_SUBMITTED, UPLOAD_BYTES
from services.api.schemas import (
    ArtifactListPublic,
    ArtifactPublic,
    DatasetFilePublic,
    DatasetPublic,
    JobListPublic,
)
from services.api.uploads import UPLOAD_SLOTS, parse_job_upload, video_limits
from services.assets import list_assets
from services.core.dag import JobState
from services.core.errors import ObjectNotFound
from services.core.manifest import parse_manifest
from services.dataset.assemble import COMPLETION_MANIFEST
from services.store import repo
from services.store.models import Job
from services.workers import orchestrator
from services.workers.celery_app import enqueue, ping_broker
from services.workers.job_report import JobPublic, job_public, job_summary
from services.workers.submission import BrokerUnavailable, UploadedVideo, submit_job

log = logging.getLogger(__name__)
router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

_MULTIPART_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["video", "manifest"],
                    "properties": {
                        "video": {
                            "type": "string",
                            "format": "binary",
                            "description": "the workspace capture (mp4, mov, mkv, webm, avi)",
                        },
                        "manifest": {
                            "type": "string",
                            "description": "workspace manifest JSON (/v1/schemas/manifest)",
                        },
                        "fixed_still": {
                            "type": "string",
                            "format": "binary",
                            "description": "optional PNG/JPEG from the fixed camera at the "
                            "capture joints (anchors the reconstruction to the robot)",
                        },
                        "wrist_still": {
                            "type": "string",
                            "format": "binary",
                            "description": "optional PNG/JPEG from the wrist camera at the "
                            "capture joints",
                        },
                    },
                }
            }
        },
    }
}


def _enqueue_strict(refs) -> None:
    for ref in refs:
        enqueue(ref)


def _own_job(session, tenant_id: str, job_id: str) -> Job:
    job = repo.get_job(session, tenant_id=tenant_id, job_id=job_id)
    if job is None:  # another tenant's job is indistinguishable from a missing one
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {job_id} not found")
    return job


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=JobPublic,
    openapi_extra=_MULTIPART_BODY,
    responses={
        413: {"description": "upload too large"},
        422: {"description": "not a video / invalid manifest"},
        503: {"description": "database, broker or store unavailable"},
    },
)
async def create_job(
    request: Request,
    response: Response,
    tenant: TenantDep,
    rt: RuntimeDep,
    idempotency_key: Annotated[str | None, Header(max_length=256)] = None,
) -> JobPublic:
    try:
        await run_in_threadpool(ping_broker)
    except Exception as exc:
        raise BrokerUnavailable(f"message broker unavailable: {exc}") from exc
    settings = rt.settings
    with UPLOAD_SLOTS.hold(tenant.id, settings.max_concurrent_uploads_per_tenant):
        upload = await parse_job_upload(
            request.headers.get("content-type", ""),
            request.headers.get("content-length"),
            request.stream(),
            max_video_bytes=settings.max_upload_bytes,
            max_manifest_bytes=settings.max_manifest_bytes,
            tmp_dir=settings.upload_tmp_dir,
            max_still_pixels=settings.max_still_pixels,
        )
        try:
            manifest = parse_manifest(upload.manifest, library_assets=list_assets())
            result = await run_in_threadpool(
                submit_job,
                rt,
                tenant_id=tenant.id,
                manifest=manifest,
                video=UploadedVideo(upload.video_path, upload.filename, upload.size, upload.sha256),
                idempotency_key=idempotency_key,
                enqueue=_enqueue_strict,
                stills=upload.stills,
                video_limits=video_limits(settings),
            )
        finally:
            upload.video_path.unlink(missing_ok=True)
    if result.created:
        JOBS_SUBMITTED.inc()
        UPLOAD_BYTES.inc(upload.size)
    else:
        response.headers["Idempotent-Replayed"] = "true"
    response.headers["Location"] = f"/v1/jobs/{result.job_id}"
    return await run_in_threadpool(_load_public, rt, tenant.id, result.job_id)


def _load_public(rt, tenant_id: str, job_id: str) -> JobPublic:
    with rt.session() as s:
        job = _own_job(s, tenant_id, job_id)
        return job_public(job, repo.list_costs(s, job_id=job.id))


# Read routes open their session inside the function and build the response before it closes:
# a session held until FastAPI has serialised the response starves the connection pool under
# concurrency (bench/backbone.py measured 40 % 503s at 200 in flight before this).


@router.get("", response_model=JobListPublic)
def list_jobs(
    tenant: TenantDep,
    rt: RuntimeDep,
    status_filter: Annotated[JobState | None, Query(alias="status")] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> JobListPublic:
    with rt.session() as s:
        page = repo.list_jobs(
            s,
            tenant_id=tenant.id,
            status=status_filter.value if status_filter else None,
            limit=limit,
            offset=offset,
        )
        items = [job_summary(j) for j in page.items]
    next_offset = offset + limit if offset + limit < page.total else None
    return JobListPublic(
        items=items, total=page.total, limit=limit, offset=offset, next_offset=next_offset
    )


@router.get("/{job_id}", response_model=JobPublic)
def get_job(job_id: str, tenant: TenantDep, rt: RuntimeDep) -> JobPublic:
    return _load_public(rt, tenant.id, job_id)


@router.post("/{job_id}/cancel", response_model=JobPublic)
def cancel_job(job_id: str, tenant: TenantDep, rt: RuntimeDep) -> JobPublic:
    with rt.session() as s:
        orchestrator.cancel_job(s, job=_own_job(s, tenant.id, job_id))
    return _load_public(rt, tenant.id, job_id)


@router.post("/{job_id}/retry", response_model=JobPublic)
def retry_job(job_id: str, rt: RuntimeDep, tenant: TenantDep) -> JobPublic:
    with rt.session() as s:
        job = _own_job(s, tenant.id, job_id)
        if job.status not in (JobState.FAILED, JobState.CANCELLED):
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"job is {job.status}; only failed or cancelled jobs can be retried",
            )
        ready = orchestrator.retry_job(s, job=job, available=rt.available)
    for ref in ready:  # QUEUED in the database already: a failed send is resent by the reconciler
        try:
            enqueue(ref)
        except Exception as exc:
            log.warning("enqueue after retry failed, reconciler will resend: %s", exc)
    return _load_public(rt, tenant.id, job_id)


@router.get("/{job_id}/artifacts", response_model=ArtifactListPublic)
def list_artifacts(
    job_id: str,
    tenant: TenantDep,
    rt: RuntimeDep,
    stage: Annotated[str | None, Query(max_length=64)] = None,
) -> ArtifactListPublic:
    with rt.session() as s:
        job = _own_job(s, tenant.id, job_id)
        artifacts = [
            (a.key, a.stage, a.shard, a.size, a.sha256)
            for a in repo.list_artifacts(s, job_id=job.id, stage=stage)
        ]
    expiry = rt.settings.presign_expiry_s
    expires_at = datetime.now(UTC) + timedelta(seconds=expiry)
    items = [
        ArtifactPublic(
            key=key,
            stage=stage_name,
            shard=shard,
            size=size,
            sha256=sha,
            url=rt.store.presigned_url(key, expiry),
            expires_at=expires_at,
        )
        for key, stage_name, shard, size, sha in artifacts
    ]
    return ArtifactListPublic(items=items)


@router.get("/{job_id}/dataset", response_model=DatasetPublic)
def get_dataset(job_id: str, tenant: TenantDep, rt: RuntimeDep) -> DatasetPublic:
    """The published dataset of a succeeded job; 409 while the job has none yet."""
    with rt.session() as s:
        job = _own_job(s, tenant.id, job_id)
        job_status = job.status
    prefix = f"datasets/{tenant.id}/{job_id}/"
    try:
        manifest = json.loads(rt.store.get_bytes(prefix + COMPLETION_MANIFEST))
    except ObjectNotFound:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"job is {job_status} and has no published dataset yet",
        ) from None
    expiry = rt.settings.presign_expiry_s
    return DatasetPublic(
        job_id=job_id,
        repo_id=manifest["repo_id"],
        prefix=prefix,
        episodes=manifest["episodes"],
        frames=manifest["frames"],
        fps=manifest["fps"],
        files=[
            DatasetFilePublic(**f, url=rt.store.presigned_url(prefix + f["path"], expiry))
            for f in manifest["files"]
        ],
        expires_at=datetime.now(UTC) + timedelta(seconds=expiry),
    )
