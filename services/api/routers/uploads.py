"""/v1/uploads: a capture video, a deployment-camera still or an object mesh sent as the raw request
body, checked like a job upload (size limit while streaming, sniffed, probed; a mesh like an
object_mesh part) and stored once per tenant under its sha256; batch lines (/v1/batches) name it
by id."""

from __future__ import annotations

import hashlib
import logging
import tempfile
from collections.abc import AsyncIterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from pydantic import BaseModel
from sqlalchemy.exc import IntegrityError
from starlette.concurrency import run_in_threadpool

from services.api.deps import RuntimeDep, TenantDep
from services.api.metrics import UPLOAD_BYTES
from services.api.uploads import (
    MAX_STILL_BYTES,
    UPLOAD_SLOTS,
    UploadTooLarge,
    check_still_pixels,
    sniff_image,
    video_limits,
)
from services.assets.uploaded import MeshLimits, check_uploaded_mesh, sniff_mesh
from services.core.errors import InvalidInput, NotAVideoError
from services.reconstruction.frames import (
    SNIFF_BYTES,
    describe_bytes,
    probe_video_isolated,
    sniff_video_container,
)
from services.store import repo
from services.store.models import Upload

log = logging.getLogger(__name__)
router = APIRouter(prefix="/v1/uploads", tags=["uploads"])

_RAW_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/octet-stream": {
                "schema": {
                    "type": "string",
                    "format": "binary",
                    "description": "a capture video (mp4, mov, mkv, webm, avi), a PNG/JPEG "
                    "deployment-camera still or an object mesh (GLB, glTF with embedded data, "
                    "OBJ, PLY, STL), as the raw body (curl -T FILE)",
                }
            }
        },
    }
}


class StoredUploadPublic(BaseModel):
    upload_id: str
    sha256: str
    size: int
    kind: str  # video | image | mesh
    filename: str
    probe: dict[str, Any]
    created_at: datetime


def stored_upload_public(record: Upload) -> StoredUploadPublic:
    return StoredUploadPublic(
        upload_id=record.id,
        sha256=record.sha256,
        size=record.size,
        kind=record.kind,
        filename=record.filename,
        probe=record.probe,
        created_at=record.created_at,
    )


@dataclass
class SpooledUpload:
    """A request body on local disk: its size in bytes, sha256, kind ("video" | "image" |
    "mesh") and the format sniffed from its first bytes ("mp4", "png", "glb", ...)."""

    path: Path
    size: int
    sha256: str
    kind: str
    format: str


def sniff_upload(head: bytes, filename: str = "") -> tuple[str, str]:
    """("video", container), ("image", "png" | "jpeg") or ("mesh", "glb" | "gltf" | "obj" |
    "ply" | "stl") from a file's first bytes (a binary STL by its file name); raises
    NotAVideoError saying what was found otherwise."""
    container = sniff_video_container(head)
    if container is not None:
        return "video", container
    image = sniff_image(head)
    if image is not None:
        return "image", image
    mesh = sniff_mesh(head, filename)
    if mesh is not None:
        return "mesh", mesh
    raise NotAVideoError(
        f"not a video, a PNG/JPEG still or a mesh (GLB, glTF, OBJ, PLY, STL): "
        f"found {describe_bytes(head)}"
    )


async def spool_upload(
    body: AsyncIterator[bytes],
    *,
    max_video_bytes: int,
    tmp_dir: Path | None = None,
    max_mesh_bytes: int | None = None,
    filename: str = "",
) -> SpooledUpload:
    """Writes the body to a temporary file while counting, hashing and sniffing it, so an
    oversized (UploadTooLarge; a still may have MAX_STILL_BYTES, a mesh max_mesh_bytes) or
    unrecognised (NotAVideoError) body is refused before it is on disk in full. The caller
    deletes path."""
    tmp = tempfile.NamedTemporaryFile(prefix="dream-upload-", dir=tmp_dir, delete=False)
    path = Path(tmp.name)
    digest = hashlib.sha256()
    head, size, sniffed, limit = b"", 0, None, max_video_bytes
    try:
        async for chunk in body:
            if not chunk:
                continue
            size += len(chunk)
            if sniffed is None:
                head += chunk[: SNIFF_BYTES - len(head)]
                if len(head) >= SNIFF_BYTES:
                    sniffed = sniff_upload(head, filename)
                    if sniffed[0] == "image":
                        limit = min(limit, MAX_STILL_BYTES)
                    elif sniffed[0] == "mesh" and max_mesh_bytes is not None:
                        limit = min(limit, max_mesh_bytes)
            if size > limit:
                raise UploadTooLarge(f"upload is larger than the limit of {limit} bytes")
            await run_in_threadpool(_write_and_hash, tmp, digest, chunk)
        if size == 0:
            raise NotAVideoError("not a video: found empty file")
        if sniffed is None:
            sniffed = sniff_upload(head, filename)
            if sniffed[0] == "mesh" and max_mesh_bytes is not None and size > max_mesh_bytes:
                raise UploadTooLarge(f"upload is larger than the limit of {max_mesh_bytes} bytes")
        tmp.close()
        return SpooledUpload(path, size, digest.hexdigest(), *sniffed)
    except BaseException:
        tmp.close()
        path.unlink(missing_ok=True)
        raise


def _write_and_hash(tmp, digest, chunk: bytes) -> None:
    """Blocking disk write and hashing: run in a worker thread, off the event loop."""
    digest.update(chunk)
    tmp.write(chunk)


def _store_upload(rt, tenant_id: str, spooled: SpooledUpload, filename: str) -> tuple[Upload, bool]:
    """The tenant's upload with these bytes: the existing one (False) or a new one (True),
    probed and put into the store first."""
    with rt.session() as s:
        existing = repo.get_upload_by_sha256(s, tenant_id=tenant_id, sha256=spooled.sha256)
    if existing is not None:
        return existing, False
    if spooled.kind == "video":  # in a bounded child process: a hostile file never costs the API
        probe = probe_video_isolated(spooled.path, video_limits(rt.settings)).to_dict()
    elif spooled.kind == "mesh":  # counted from its headers, then loaded in a bounded child
        _counts, check = check_uploaded_mesh(
            spooled.path,
            part="upload",
            filename=filename,
            limits=MeshLimits.from_settings(rt.settings),
        )
        probe = {"format": spooled.format, "size_bytes": spooled.size, **check.to_dict()}
    else:
        check_still_pixels(
            spooled.path.read_bytes(), name="upload", max_pixels=rt.settings.max_still_pixels
        )
        probe = {"format": spooled.format, "size_bytes": spooled.size}
    # Content-addressed: the same bytes always land on the same key, so a concurrent duplicate
    # overwrites the object with identical bytes and then loses the unique constraint below.
    key = f"uploads/{tenant_id}/sha256/{spooled.sha256}/{spooled.kind}"
    rt.store.put_file(key, spooled.path)
    try:
        with rt.session() as s:
            record = repo.create_upload(
                s,
                tenant_id=tenant_id,
                sha256=spooled.sha256,
                size=spooled.size,
                kind=spooled.kind,
                filename=filename,
                key=key,
                probe=probe,
            )
        return record, True
    except IntegrityError:
        with rt.session() as s:
            winner = repo.get_upload_by_sha256(s, tenant_id=tenant_id, sha256=spooled.sha256)
        if winner is None:
            _forget_object(rt, tenant_id, spooled.sha256, key)
            raise
        return winner, False
    except BaseException:  # the database refused the row (a NUL in the filename, or it is down)
        _forget_object(rt, tenant_id, spooled.sha256, key)
        raise


def _forget_object(rt, tenant_id: str, sha256: str, key: str) -> None:
    """Deletes the object just put for an upload whose row was not written, unless a row of
    these bytes exists meanwhile (a concurrent request's: the key is shared). When even that
    check fails the object stays: an orphan costs bytes, deleting a winner's object loses it."""
    try:
        with rt.session() as s:
            if repo.get_upload_by_sha256(s, tenant_id=tenant_id, sha256=sha256) is not None:
                return
        rt.store.delete(key)
    except Exception as exc:  # the request's own error is the one to answer with
        log.warning("could not remove the object of a refused upload: %s", type(exc).__name__)


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=StoredUploadPublic,
    openapi_extra=_RAW_BODY,
    responses={
        200: {"description": "the tenant already had these bytes: the same upload"},
        413: {"description": "upload too large"},
        415: {"description": "multipart body (send the file itself)"},
        422: {"description": "not a video, a PNG/JPEG still or a mesh, or over a limit"},
        429: {"description": "too many uploads in flight for this tenant (Retry-After)"},
        503: {"description": "database or store unavailable"},
    },
)
async def create_upload(
    request: Request,
    response: Response,
    tenant: TenantDep,
    rt: RuntimeDep,
    filename: Annotated[str | None, Query(max_length=256)] = None,
) -> StoredUploadPublic:
    settings = rt.settings
    declared = request.headers.get("content-length")
    if declared is not None:
        if not declared.isdigit():
            raise InvalidInput("Content-Length is not a number")
        if int(declared) > settings.max_upload_bytes:
            raise UploadTooLarge(
                f"request body of {declared} bytes exceeds the upload limit "
                f"of {settings.max_upload_bytes} bytes"
            )
    if request.headers.get("content-type", "").startswith("multipart/"):
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            "send the file itself as the body (curl -T FILE or --data-binary @FILE), "
            "not a multipart form",
        )
    async with UPLOAD_SLOTS.hold_async(
        tenant.id, settings.max_concurrent_uploads_per_tenant, redis_url=settings.broker_url
    ):
        spooled = await spool_upload(
            request.stream(),
            max_video_bytes=settings.max_upload_bytes,
            tmp_dir=settings.upload_tmp_dir,
            max_mesh_bytes=settings.max_mesh_bytes,
            filename=filename or "",
        )
        try:
            record, created = await run_in_threadpool(
                _store_upload, rt, tenant.id, spooled, filename or spooled.kind
            )
        finally:
            spooled.path.unlink(missing_ok=True)
    if created:
        UPLOAD_BYTES.inc(spooled.size)
    else:
        response.status_code = status.HTTP_200_OK
    response.headers["Location"] = f"/v1/uploads/{record.id}"
    return stored_upload_public(record)


@router.get("/{upload_id}", response_model=StoredUploadPublic)
def get_upload(upload_id: str, tenant: TenantDep, rt: RuntimeDep) -> StoredUploadPublic:
    with rt.session() as s:
        record = repo.get_upload(s, tenant_id=tenant.id, upload_id=upload_id)
        if record is None:  # another tenant's upload is indistinguishable from a missing one
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"upload {upload_id} not found")
        return stored_upload_public(record)
