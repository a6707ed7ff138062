"""/v1/batches: many jobs in one JSON Lines request, one job per line from stored uploads (the
video, stills and object meshes / videos by upload id), each line answered on its own and atomic
on its own; GET aggregates the batch's jobs' states."""

from __future__ import annotations

import json
import logging
from collections.abc import AsyncIterator
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from fastapi import APIRouter, HTTPException, Request, Response, status
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from starlette.concurrency import run_in_threadpool

from services.api.deps import RuntimeDep, TenantDep
from services.api.metrics import JOBS_SUBMITTED
from services.api.problems import unavailable_reason
from services.api.uploads import MAX_OBJECT_PARTS, OBJECT_PART, UploadTooLarge
from services.assets import list_assets
from services.core.dag import TERMINAL_JOB_STATES
from services.core.errors import InvalidInput, TransientError
from services.core.manifest import WorkspaceManifest, parse_manifest
from services.store import repo
from services.store.models import Batch
from services.workers.celery_app import enqueue, ping_broker
from services.workers.job_report import JobSummaryPublic, job_summary
from services.workers.submission import (
    BrokerUnavailable,
    IdempotencyConflict,
    StoredUpload,
    check_object_names,
    submit_job_from_upload,
)

log = logging.getLogger(__name__)
router = APIRouter(prefix="/v1/batches", tags=["batches"])

JSONL_CONTENT_TYPES = frozenset(
    {"application/x-ndjson", "application/jsonl", "application/json-lines", "text/plain"}
)
_STILL_FIELDS = {"fixed": "fixed_still", "wrist": "wrist_still"}

_JSONL_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/x-ndjson": {
                "schema": {
                    "type": "string",
                    "description": 'one job per line: {"upload": ID, "manifest": {...}, '
                    '"stills": {"fixed": ID|null, "wrist": ID|null}, "objects": '
                    '{"object_mesh.<name>": ID, "object_video.<name>": ID}, '
                    '"idempotency_key": "..."}',
                }
            }
        },
    }
}


# --- what a line holds ---------------------------------------------------------------------


class StillsIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    fixed: str | None = Field(default=None, max_length=64)
    wrist: str | None = Field(default=None, max_length=64)


class BatchLineIn(BaseModel):
    """One line of a batch: an uploaded video, a manifest, optional uploaded stills, optional
    object uploads (part "object_mesh.<name>" -> a mesh upload id, "object_video.<name>" -> a
    video upload id, as the parts of POST /v1/jobs) and an optional idempotency key (shared
    with the Idempotency-Key header of POST /v1/jobs)."""

    model_config = ConfigDict(extra="forbid")

    upload: str = Field(min_length=1, max_length=64)
    manifest: dict[str, Any]
    stills: StillsIn = StillsIn()
    objects: dict[str, str] = Field(default_factory=dict, max_length=MAX_OBJECT_PARTS)
    idempotency_key: str | None = Field(default=None, min_length=1, max_length=256)

    @field_validator("objects")
    @classmethod
    def _object_parts(cls, value: dict[str, str]) -> dict[str, str]:
        for part, upload_id in value.items():
            if not OBJECT_PART.match(part):
                raise ValueError(
                    f"{part!r} is not object_mesh.<name> or object_video.<name> "
                    "(name: letters, digits, _ and -, at most 64)"
                )
            if not 1 <= len(upload_id) <= 64:
                raise ValueError(f"{part}: an upload id has 1 to 64 characters")
        return value


@dataclass(frozen=True)
class RawLine:
    number: int  # 1-based, counting every line of the body (blank ones too)
    text: bytes


@dataclass(frozen=True)
class ParsedLine:
    line: BatchLineIn
    manifest: WorkspaceManifest


async def read_jsonl_lines(
    body: AsyncIterator[bytes], *, max_lines: int, max_bytes: int
) -> list[RawLine]:
    """The non-blank lines of a JSON Lines body, with their line numbers. Raises UploadTooLarge
    (413) as soon as the body passes max_bytes or holds more than max_lines lines, so an
    oversized batch is refused whole, before any of its jobs is made."""
    lines: list[RawLine] = []
    pending: list[bytes] = []
    total = number = 0

    def finish(text: bytes) -> None:
        nonlocal number
        number += 1
        if text.strip():
            lines.append(RawLine(number, text.rstrip(b"\r")))
            if len(lines) > max_lines:
                raise UploadTooLarge(
                    f"batch has more than {max_lines} lines (DREAM_MAX_BATCH_LINES); split it"
                )

    async for chunk in body:
        total += len(chunk)
        if total > max_bytes:
            raise UploadTooLarge(f"batch body is larger than {max_bytes} bytes; split it")
        first, *rest = chunk.split(b"\n")
        pending.append(first)
        for part in rest:
            finish(b"".join(pending))
            pending = [part]
    finish(b"".join(pending))
    return lines


def parse_batch_line(raw: RawLine) -> ParsedLine:
    """The line's fields and its validated manifest; raises InvalidInput with one
    {path, message} per problem (manifest paths prefixed "manifest.")."""
    where = f"line {raw.number}"
    try:
        data = json.loads(raw.text.decode("utf-8"))
    except UnicodeDecodeError:
        raise InvalidInput(
            f"{where} is not UTF-8 text", errors=[{"path": "$", "message": "not UTF-8"}]
        ) from None
    except json.JSONDecodeError as exc:
        message = f"malformed JSON: {exc.msg} at column {exc.colno}"
        raise InvalidInput(
            f"{where}: {message}", errors=[{"path": "$", "message": message}]
        ) from None
    if not isinstance(data, dict):
        raise InvalidInput(
            f"{where} is not a JSON object",
            errors=[{"path": "$", "message": f"expected an object, found {type(data).__name__}"}],
        )
    try:
        line = BatchLineIn.model_validate(data)
    except ValidationError as exc:
        errors = [
            {"path": ".".join(str(p) for p in e["loc"]) or "$", "message": e["msg"]}
            for e in exc.errors(include_url=False)
        ]
        raise InvalidInput(f"{where} is invalid", errors=errors) from None
    try:
        manifest = parse_manifest(line.manifest, library_assets=list_assets())
    except InvalidInput as exc:
        errors = [{**e, "path": f"manifest.{e['path']}"} for e in exc.errors]
        raise InvalidInput(f"{where}: {exc.message}", errors=errors) from None
    return ParsedLine(line, manifest)


# --- what a batch answers ------------------------------------------------------------------


class BatchJobPublic(JobSummaryPublic):
    shards: int  # stage shards of the job's DAG
    shards_succeeded: int


class BatchLinePublic(BaseModel):
    line: int
    status: int  # 202 job created, 200 replayed (same idempotency key, same line), 422, 503
    job: BatchJobPublic | None = None
    replayed: bool = False
    errors: list[dict[str, Any]] = []


class BatchPublic(BaseModel):
    batch_id: str
    created_at: datetime
    line_count: int
    results: list[BatchLinePublic]
    counts: dict[str, int]  # the batch's distinct jobs by status
    done: bool  # every job of the batch is succeeded, failed or cancelled


def _batch_public(rt, batch: Batch) -> BatchPublic:
    with rt.session() as s:
        lines = repo.list_batch_lines(s, batch_id=batch.id)
        jobs = {
            p.job.id: BatchJobPublic(
                **job_summary(p.job).model_dump(),
                shards=p.shards,
                shards_succeeded=p.shards_succeeded,
            )
            for p in repo.batch_job_progress(s, batch_id=batch.id)
        }
    counts: dict[str, int] = {}
    for job in jobs.values():
        counts[job.status] = counts.get(job.status, 0) + 1
    return BatchPublic(
        batch_id=batch.id,
        created_at=batch.created_at,
        line_count=batch.line_count,
        results=[
            BatchLinePublic(
                line=row.line,
                status=row.status,
                job=jobs.get(row.job_id) if row.job_id else None,
                replayed=row.replayed,
                errors=row.errors or [],
            )
            for row in lines
        ],
        counts=counts,
        done=all(job.status in TERMINAL_JOB_STATES for job in jobs.values()),
    )


# --- one line ------------------------------------------------------------------------------


def _enqueue_strict(refs) -> None:
    for ref in refs:
        enqueue(ref)


def _line_uploads(
    rt, tenant_id: str, line: BatchLineIn
) -> tuple[StoredUpload, dict[str, StoredUpload], dict[str, StoredUpload]]:
    """The line's video, stills and object uploads (of this tenant only: another tenant's id
    is an unknown one); InvalidInput naming each unknown or wrong one."""
    wanted = {"upload": (line.upload, "video")}
    for field in _STILL_FIELDS:
        upload_id = getattr(line.stills, field)
        if upload_id:
            wanted[f"stills.{field}"] = (upload_id, "image")
    for part, upload_id in line.objects.items():
        wanted[f"objects.{part}"] = (upload_id, part.split(".", 1)[0].removeprefix("object_"))
    found: dict[str, StoredUpload] = {}
    errors = []
    with rt.session() as s:
        for path, (upload_id, kind) in wanted.items():
            record = repo.get_upload(s, tenant_id=tenant_id, upload_id=upload_id)
            if record is None:
                errors.append({"path": path, "message": f"unknown upload id {upload_id!r}"})
            elif record.kind != kind:
                errors.append(
                    {"path": path, "message": f"upload {upload_id} is {record.kind}, not {kind}"}
                )
            else:
                found[path] = StoredUpload.from_record(record)
    if errors:
        raise InvalidInput("; ".join(e["message"] for e in errors), errors=errors)
    stills = {
        name: found[f"stills.{field}"]
        for field, name in _STILL_FIELDS.items()
        if f"stills.{field}" in found
    }
    objects = {part: found[f"objects.{part}"] for part in line.objects}
    return found["upload"], stills, objects


def _check_line_objects(parsed: ParsedLine) -> None:
    """The line's objects match its manifest's "upload:<name>" assets (one object_mesh.<name>
    or object_video.<name> each, none unnamed); InvalidInput with the manifest's paths
    prefixed "manifest." like parse_batch_line's."""
    parts = {part: f"objects.{part}" for part in parsed.line.objects}
    try:
        check_object_names(parsed.manifest, parts)
    except InvalidInput as exc:
        line_paths = set(parts.values())
        errors = [
            e if e["path"] in line_paths else {**e, "path": f"manifest.{e['path']}"}
            for e in exc.errors
        ]
        raise InvalidInput(exc.message, errors=errors) from None


def _submit_line(rt, tenant_id: str, batch_id: str, raw: RawLine) -> None:
    """Makes (or replays) the line's job and records the line's result; the job's rows and its
    line row commit together, so a line either made its job or left nothing behind."""
    status_code, errors, job_id, replayed = 422, [], None, False
    try:
        parsed = parse_batch_line(raw)
        _check_line_objects(parsed)
        video, stills, objects = _line_uploads(rt, tenant_id, parsed.line)
        result = submit_job_from_upload(
            rt,
            tenant_id=tenant_id,
            manifest=parsed.manifest,
            video=video,
            stills=stills,
            objects=objects,
            idempotency_key=parsed.line.idempotency_key,
            enqueue=_enqueue_strict,
            on_created=lambda s, new_job: repo.add_batch_line(
                s, batch_id=batch_id, line=raw.number, status=202, job_id=new_job
            ),
        )
    except IdempotencyConflict:
        errors = [
            {
                "path": "idempotency_key",
                "message": "idempotency key already used with a different line "
                "(manifest, upload or stills)",
            }
        ]
    except InvalidInput as exc:  # a tenant limit is 422 or 429 (LimitExceeded.status_code)
        status_code = getattr(exc, "status_code", 422)
        errors = exc.errors or [{"path": "$", "message": exc.message}]
    except (BrokerUnavailable, TransientError) as exc:
        log.warning("batch line %d: %s", raw.number, exc)
        reason = f"service unavailable: {unavailable_reason(exc)}"
        status_code, errors = 503, [{"path": "$", "message": reason}]
    else:
        if result.created:
            JOBS_SUBMITTED.inc()
            return  # recorded in the job's transaction
        status_code, job_id, replayed = 200, result.job_id, True
    with rt.session() as s:
        repo.add_batch_line(
            s,
            batch_id=batch_id,
            line=raw.number,
            status=status_code,
            job_id=job_id,
            replayed=replayed,
            errors=errors,
        )


def _run_batch(rt, tenant_id: str, lines: list[RawLine]) -> Batch:
    with rt.session() as s:
        batch = repo.create_batch(s, tenant_id=tenant_id, line_count=len(lines))
    for raw in lines:
        _submit_line(rt, tenant_id, batch.id, raw)
    return batch


# --- routes --------------------------------------------------------------------------------


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=BatchPublic,
    openapi_extra=_JSONL_BODY,
    responses={
        413: {"description": "more than DREAM_MAX_BATCH_LINES lines, or the body too large"},
        415: {"description": "not a JSON Lines body"},
        422: {"description": "no lines"},
        503: {"description": "database or broker unavailable"},
    },
)
async def create_batch(
    request: Request, response: Response, tenant: TenantDep, rt: RuntimeDep
) -> BatchPublic:
    """One job per line; each line gets its own result (202 with the job, 200 replayed, 422
    with the paths of its problems, 503) and the other lines go on. Malformed JSON on a line
    is that line's 422; only the limits (413), the media type (415) and an empty body (422)
    answer for the whole request."""
    mime = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if mime not in JSONL_CONTENT_TYPES:
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"expected a JSON Lines body (Content-Type: application/x-ndjson), got {mime!r}",
        )
    settings = rt.settings
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > settings.max_batch_bytes:
        raise UploadTooLarge(
            f"batch body of {declared} bytes is larger than {settings.max_batch_bytes} bytes"
        )
    lines = await read_jsonl_lines(
        request.stream(), max_lines=settings.max_batch_lines, max_bytes=settings.max_batch_bytes
    )
    if not lines:
        raise InvalidInput("the batch has no lines", errors=[{"path": "body", "message": "empty"}])
    try:
        await run_in_threadpool(ping_broker)
    except Exception as exc:
        raise BrokerUnavailable(f"message broker unavailable: {exc}") from exc
    batch = await run_in_threadpool(_run_batch, rt, tenant.id, lines)
    response.headers["Location"] = f"/v1/batches/{batch.id}"
    return await run_in_threadpool(_batch_public, rt, batch)


@router.get("/{batch_id}", response_model=BatchPublic)
def get_batch(batch_id: str, tenant: TenantDep, rt: RuntimeDep) -> BatchPublic:
    with rt.session() as s:
        batch = repo.get_batch(s, tenant_id=tenant.id, batch_id=batch_id)
    if batch is None:  # another tenant's batch is indistinguishable from a missing one
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"batch {batch_id} not found")
    return _batch_public(rt, batch)
