"""/v1/jobs: submit (multipart video + manifest), list, inspect, cancel, retry, artifacts."""

from __future__ import annotations

import json
import logging
from bisect import bisect_right
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Annotated
from urllib.parse import urlencode

from fastapi import APIRouter, Depends, Header, HTTPException, Query, Request, Response, status
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from services.api import job_status
from services.api.deps import RuntimeDep, TenantDep
from services.api.metrics import JOBS_SUBMITTED, UPLOAD_BYTES
from services.api.schemas import (
    ArtifactListPublic,
    ArtifactPublic,
    DatasetFilePublic,
    DatasetPublic,
    JobListPublic,
    JobPagePublic,
)
from services.api.uploads import UPLOAD_SLOTS, parse_job_upload, video_limits
from services.assets import list_assets
from services.assets.uploaded import MeshLimits
from services.core.dag import JobState
from services.core.errors import ObjectNotFound
from services.core.manifest import parse_manifest
from services.dataset.assemble import COMPLETION_MANIFEST
from services.store import repo
from services.store.db import transact_retrying_deadlocks
from services.store.models import Job, Tenant
from services.workers import orchestrator
from services.workers.attempt_outputs import attempts_root
from services.workers.celery_app import enqueue, ping_broker
from services.workers.job_report import JobPublic, job_public, job_summary
from services.workers.submission import (
    BrokerUnavailable,
    UploadedObject,
    UploadedVideo,
    check_object_parts,
    submit_job,
)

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
                        "object_mesh.<name>": {
                            "type": "string",
                            "format": "binary",
                            "description": "optional mesh of an object (GLB/glTF with its "
                            'textures, OBJ, PLY, STL) named by objects[].asset "upload:<name>"',
                        },
                        "object_video.<name>": {
                            "type": "string",
                            "format": "binary",
                            "description": "optional 10-30 s orbit video of an object alone on "
                            'a flat surface, named by objects[].asset "upload:<name>"',
                        },
                    },
                }
            }
        },
    }
}


# Stage rows, cost entries and artifacts come in pages of at most this many by default (a job
# with tens of thousands of shards would otherwise be one response of tens of MB).
DEFAULT_PAGE = 1000
MAX_PAGE = 5000
PageLimit = Annotated[int, Query(ge=1, le=MAX_PAGE, description="rows per page")]
RowCursor = Annotated[
    int | None, Query(ge=0, description="the previous page's `*_next` link carries it")
]


@dataclass(frozen=True)
class ReportPage:
    """Which page of a job report's stage rows and cost entries: the rows after the cursor
    (a row id; None: from the first), at most limit of them."""

    stages_limit: int = DEFAULT_PAGE
    stages_cursor: int | None = None
    costs_limit: int = DEFAULT_PAGE
    costs_cursor: int | None = None


def _page(items: list, ids: list[int], cursor: int | None, limit: int) -> tuple[list, int | None]:
    """items[k] has row id ids[k] (ascending): the page after cursor and the cursor of the next
    page (None on the last)."""
    start = bisect_right(ids, cursor) if cursor is not None else 0
    end = start + limit
    return items[start:end], ids[end - 1] if end < len(ids) else None


async def _cached_tenant(request: Request, rt: RuntimeDep) -> Tenant:
    # job_status is used at request time only: it and the dashboard import each other's
    # packages, so either may be imported first.
    return await job_status.cached_tenant(request, rt)


CachedTenantDep = Annotated[Tenant, Depends(_cached_tenant)]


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
    response_model=JobPagePublic,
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
) -> JobPagePublic:
    try:
        await run_in_threadpool(ping_broker)
    except Exception as exc:
        raise BrokerUnavailable(f"message broker unavailable: {exc}") from exc
    settings = rt.settings
    async with UPLOAD_SLOTS.hold_async(
        tenant.id, settings.max_concurrent_uploads_per_tenant, redis_url=settings.broker_url
    ):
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
            objects = {
                part: UploadedObject(part, o.path, o.size, o.sha256, o.format, o.filename)
                for part, o in upload.objects.items()
            }
            await run_in_threadpool(  # meshes load in a bounded child process
                check_object_parts,
                manifest,
                objects,
                mesh_limits=MeshLimits.from_settings(settings),
                video_limits=video_limits(settings),
            )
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
                objects=objects,
            )
        finally:
            upload.discard()
    job_status.forget_job(tenant.id, result.job_id)  # the tenant's list pages show it at once
    if result.created:
        JOBS_SUBMITTED.inc()
        UPLOAD_BYTES.inc(upload.size)
    else:
        response.headers["Idempotent-Replayed"] = "true"
    response.headers["Location"] = f"/v1/jobs/{result.job_id}"
    return await run_in_threadpool(_load_public, rt, tenant.id, result.job_id)


def _load_public(rt, tenant_id: str, job_id: str, page: ReportPage = ReportPage()) -> JobPagePublic:
    with rt.session() as s:
        job = _own_job(s, tenant_id, job_id)
        costs = repo.list_costs(s, job_id=job.id)
        report = job_public(job, costs)
        stage_ids, cost_ids = [r.id for r in job.stages], [c.id for c in costs]
    stages, stages_next = _page(report.stages, stage_ids, page.stages_cursor, page.stages_limit)
    entries, costs_next = _page(report.costs.entries, cost_ids, page.costs_cursor, page.costs_limit)
    base = f"/v1/jobs/{job_id}?"
    fields = {name: getattr(report, name) for name in JobPublic.model_fields}
    return JobPagePublic.model_construct(
        **{
            **fields,
            "stages": stages,
            "costs": report.costs.model_copy(update={"entries": entries}),
        },
        stages_total=len(stage_ids),
        stages_next=None
        if stages_next is None
        else base + urlencode({"stages_cursor": stages_next, "stages_limit": page.stages_limit}),
        cost_entries_total=len(cost_ids),
        cost_entries_next=None
        if costs_next is None
        else base + urlencode({"costs_cursor": costs_next, "costs_limit": page.costs_limit}),
    )


# Read routes open their session inside the function and build the response before it closes:
# a session held until FastAPI has serialised the response starves the connection pool under
# concurrency (bench/backbone.py measured 40 % 503s at 200 in flight before this).


# GET /v1/jobs and GET /v1/jobs/{id} answer from job_status's per-process cache: at most
# job_status.STATUS_TTL_S (0.5 s) old, computed once per period however many callers ask, with an
# ETag (If-None-Match -> 304). A hit never leaves the event loop (no thread, no database).
_STATUS_RESPONSES = {304: {"description": "not modified (If-None-Match named the ETag)"}}


def _list_page(
    rt, tenant_id: str, status_value: str | None, limit: int, offset: int
) -> JobListPublic:
    with rt.session() as s:
        page = repo.list_jobs(
            s, tenant_id=tenant_id, status=status_value, limit=limit, offset=offset
        )
        items = [job_summary(j) for j in page.items]
    next_offset = offset + limit if offset + limit < page.total else None
    return JobListPublic(
        items=items, total=page.total, limit=limit, offset=offset, next_offset=next_offset
    )


@router.get("", response_model=JobListPublic, responses=_STATUS_RESPONSES)
async def list_jobs(
    request: Request,
    tenant: CachedTenantDep,
    rt: RuntimeDep,
    status_filter: Annotated[JobState | None, Query(alias="status")] = None,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> Response:
    """The tenant's jobs, newest first (at most 0.5 s old; ETag / If-None-Match)."""
    status_value = status_filter.value if status_filter else None
    tenant_id = tenant.id
    return await job_status.cached_response(
        request,
        job_status.list_key(tenant_id, status_value, limit, offset),
        lambda: _list_page(rt, tenant_id, status_value, limit, offset),
    )


@router.get("/{job_id}", response_model=JobPagePublic, responses=_STATUS_RESPONSES)
async def get_job(
    request: Request,
    job_id: str,
    tenant: CachedTenantDep,
    rt: RuntimeDep,
    stages_limit: PageLimit = DEFAULT_PAGE,
    stages_cursor: RowCursor = None,
    costs_limit: PageLimit = DEFAULT_PAGE,
    costs_cursor: RowCursor = None,
) -> Response:
    """The job report (at most 0.5 s old; ETag / If-None-Match -> 304). Stage rows and cost
    entries come at most `*_limit` at a time; while there are more, `stages_next` /
    `cost_entries_next` is the URL of the next page."""
    page = ReportPage(stages_limit, stages_cursor, costs_limit, costs_cursor)
    tenant_id = tenant.id
    return await job_status.cached_response(
        request,
        job_status.job_key(tenant_id, job_id, page),
        lambda: _load_public(rt, tenant_id, job_id, page),
    )


def _check_own_job(rt, tenant_id: str, job_id: str) -> None:
    with rt.session() as s:
        _own_job(s, tenant_id, job_id)


def _watch_summary(rt, tenant_id: str, job_id: str) -> dict | None:
    """What a watcher sees of a job: its summary fields and stage_summary; None once gone."""
    with rt.session() as s:
        job = repo.get_job(s, tenant_id=tenant_id, job_id=job_id)
        report = job_public(job, []) if job is not None else None
    if report is None:
        return None
    return report.model_dump(mode="json", exclude={"stages", "costs", "upload"})


@router.get(
    "/{job_id}/events",
    responses={200: {"content": {"text/event-stream": {}}, "description": "the event stream"}},
)
async def job_events(request: Request, job_id: str, tenant: CachedTenantDep, rt: RuntimeDep):
    """Server-Sent Events for watchers instead of polling: a `job` event (the job's summary:
    status, error, stage_summary) at once and whenever its status, error or a stage's counts
    change, `done` once it is finished, `gone` if it disappears. The server reads each watched
    job once per 0.5 s for all its streams."""
    tenant_id = tenant.id
    await run_in_threadpool(_check_own_job, rt, tenant_id, job_id)  # 404 before streaming
    stream = job_status.job_event_stream(
        request,
        tenant_id,
        job_id,
        lambda: job_status.watch_snapshot(_watch_summary(rt, tenant_id, job_id)),
    )
    return StreamingResponse(
        stream,
        media_type="text/event-stream",
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )


@router.post("/{job_id}/cancel", response_model=JobPagePublic)
def cancel_job(job_id: str, tenant: TenantDep, rt: RuntimeDep) -> JobPagePublic:
    transact_retrying_deadlocks(
        rt.session,
        lambda s: orchestrator.cancel_job(s, job=_own_job(s, tenant.id, job_id)),
        what=f"cancel of {job_id}",
    )
    job_status.forget_job(tenant.id, job_id)
    _discard_staged_attempts(rt, job_id)
    return _load_public(rt, tenant.id, job_id)


def _discard_staged_attempts(rt, job_id: str) -> None:
    """A cancelled job's shards are fenced (their completions are refused) and each running
    attempt deletes its own staging when it stops; what killed workers left behind under
    attempts/{job}/ is deleted here (a retried job's attempts stage afresh)."""
    try:
        rt.store.delete_prefix(attempts_root(job_id))
    except Exception as exc:  # leftovers only cost space
        log.warning("staged attempts of cancelled job %s not deleted: %s", job_id, exc)


@router.post("/{job_id}/retry", response_model=JobPagePublic)
def retry_job(job_id: str, rt: RuntimeDep, tenant: TenantDep) -> JobPagePublic:
    def retry(s):
        job = _own_job(s, tenant.id, job_id)
        if job.status not in (JobState.FAILED, JobState.CANCELLED):
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"job is {job.status}; only failed or cancelled jobs can be retried",
            )
        return orchestrator.retry_job(s, job=job, available=rt.available)

    ready = transact_retrying_deadlocks(rt.session, retry, what=f"retry of {job_id}")
    job_status.forget_job(tenant.id, job_id)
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
    limit: PageLimit = DEFAULT_PAGE,
    cursor: Annotated[
        str | None, Query(max_length=1024, description="the previous page's `next` carries it")
    ] = None,
) -> ArtifactListPublic:
    """A job's artifacts by key with presigned URLs, at most `limit` at a time; `next` is the
    URL of the following page while there is one."""
    with rt.session() as s:
        job = _own_job(s, tenant.id, job_id)
        artifacts = [
            (a.key, a.stage, a.shard, a.size, a.sha256)
            for a in repo.list_artifacts(
                s, job_id=job.id, stage=stage, after_key=cursor, limit=limit + 1
            )
        ]
    more, artifacts = len(artifacts) > limit, artifacts[:limit]
    query = {"cursor": artifacts[-1][0], "limit": limit} if more else None
    if query is not None and stage:
        query["stage"] = stage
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
    next_url = f"/v1/jobs/{job_id}/artifacts?{urlencode(query)}" if query else None
    return ArtifactListPublic(items=items, next=next_url)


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
