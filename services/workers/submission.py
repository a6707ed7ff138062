"""Turning an upload into a job, shared by the API and the embedded executor: probe the video,
store it, create the job's rows, enqueue its roots -- all or nothing. Also from a video already
stored by POST /v1/uploads (a batch line), which is referenced, not copied; a job's stills are
always its own (still_key). Object parts (object_mesh.<name> / object_video.<name>) are checked
against the manifest and their limits, then stored with the job (object_part_key)."""

from __future__ import annotations

import hashlib
import json
import logging
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import delete
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from services.assets.uploaded import MeshLimits, check_uploaded_mesh, upload_asset_name
from services.core.costs import human_costs_at_submission
from services.core.dag import DagNode, plan_job_dag
from services.core.errors import InvalidInput, NotAVideoError, TransientError
from services.core.manifest import WorkspaceManifest
from services.core.quotas import TenantLimits, check_job_size, check_tenant_usage
from services.reconstruction.frames import VideoLimits, probe_video, probe_video_isolated
from services.store import repo
from services.store.models import Job, Upload, new_id, utcnow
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
class UploadedObject:
    """An object part on local disk: `part` is "object_mesh.<name>" or "object_video.<name>",
    `format` its sniffed format (a mesh: glb, gltf, obj, ply, stl; a video: its container)."""

    part: str
    path: Path
    size: int
    sha256: str
    format: str
    filename: str = ""

    @property
    def kind(self) -> str:
        return self.part.split(".", 1)[0].removeprefix("object_")

    @property
    def name(self) -> str:
        return self.part.split(".", 1)[1]


@dataclass(frozen=True)
class StoredUpload:
    """An upload already in the object store (POST /v1/uploads): a video or a still image."""

    id: str
    key: str
    filename: str
    size: int
    sha256: str
    kind: str  # video | image
    probe: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_record(cls, record: Upload) -> StoredUpload:
        return cls(
            record.id,
            record.key,
            record.filename,
            record.size,
            record.sha256,
            record.kind,
            dict(record.probe or {}),
        )


@dataclass(frozen=True)
class SubmitResult:
    job_id: str
    created: bool


def request_fingerprint(
    manifest: WorkspaceManifest, video_sha256: str, stills_sha256: Mapping[str, str] | None = None
) -> str:
    """What an idempotency key is bound to: the manifest, the video's bytes and, when given,
    the stills' bytes ({"fixed_still": sha256, ...}); without stills the hash of a batch line
    equals that of the same multipart submission."""
    canonical = json.dumps(manifest.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    text = f"{canonical}\n{video_sha256}"
    if stills_sha256:
        text += "\n" + ";".join(f"{n}={stills_sha256[n]}" for n in sorted(stills_sha256))
    return hashlib.sha256(text.encode()).hexdigest()


def _safe_filename(name: str) -> str:
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name or "video").name).strip("._")
    return (cleaned or "video")[:100]


def _stored_filename(name: str) -> str:
    """The client's file name as the job row keeps it: control characters (Postgres text
    refuses NUL) replaced, cut to the column's length."""
    limit = Job.__table__.c.upload_filename.type.length
    return re.sub(r"[\x00-\x1f\x7f]", "_", name)[:limit]


def sha256_of_file(path: Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as fh:
        while chunk := fh.read(1024 * 1024):
            digest.update(chunk)
    return digest.hexdigest()


def object_part_key(tenant_id: str, job_id: str, part: str, fmt: str) -> str:
    """Where a job's object part lives: with the job's uploads, its format as the suffix."""
    return f"{object_parts_prefix(tenant_id, job_id)}{part}.{fmt}"


def object_parts_prefix(tenant_id: str, job_id: str) -> str:
    return f"uploads/{tenant_id}/{job_id}/objects/"


def check_object_names(manifest: WorkspaceManifest, parts: Mapping[str, str]) -> None:
    """Every objects[].asset "upload:<name>" has exactly one of the parts object_mesh.<name> /
    object_video.<name>, and every part is named by an object. parts: part -> the path an
    error about it names ("body.object_mesh.cube", or a batch line's field). Raises
    InvalidInput (422) naming the manifest path or the part."""
    wanted: dict[str, str] = {}
    errors = []
    for i, obj in enumerate(manifest.objects):
        name = upload_asset_name(obj.asset)
        if name is None:
            continue
        wanted[name] = f"objects.{i}.asset"
        given = [p for p in (f"object_mesh.{name}", f"object_video.{name}") if p in parts]
        if not given:
            message = f"{obj.asset!r} needs a part object_mesh.{name} or object_video.{name}"
            errors.append({"path": f"objects.{i}.asset", "message": message})
        elif len(given) > 1:
            message = f"{obj.asset!r} has both {given[0]} and {given[1]}: send one"
            errors.append({"path": f"objects.{i}.asset", "message": message})
    for part, path in sorted(parts.items()):
        name = part.split(".", 1)[1] if "." in part else part
        if name not in wanted:
            message = f'no objects[].asset is "upload:{name}"'
            errors.append({"path": path, "message": message})
    if errors:
        summary = "; ".join(f"{e['path']}: {e['message']}" for e in errors)
        raise InvalidInput(f"object parts do not match the manifest: {summary}", errors=errors)


def check_object_parts(
    manifest: WorkspaceManifest,
    objects: Mapping[str, UploadedObject],
    *,
    mesh_limits: MeshLimits | None = None,
    video_limits: VideoLimits | None = None,
) -> None:
    """Every objects[].asset "upload:<name>" has exactly one part object_mesh.<name> or
    object_video.<name>, every part is named by an object, each mesh passes its limits and
    loads with a volume (in a bounded child process) and each video probes. Raises
    InvalidInput (422) naming the manifest path or the part."""
    check_object_names(manifest, {part: f"body.{part}" for part in objects})
    for part, upload in sorted(objects.items()):
        if upload.kind == "mesh":
            check_uploaded_mesh(
                upload.path, part=part, filename=upload.filename, limits=mesh_limits or MeshLimits()
            )
        else:
            try:
                if video_limits is None:
                    probe_video(upload.path)
                else:
                    probe_video_isolated(upload.path, video_limits)
            except InvalidInput as exc:
                raise NotAVideoError(
                    f"{part}: {exc.message}",
                    errors=[{"path": f"body.{part}", "message": exc.message}],
                ) from None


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
    video_limits: VideoLimits | None = None,
    objects: Mapping[str, UploadedObject] | None = None,
) -> SubmitResult:
    """Creates a job from a validated manifest and a local video file (and optional
    deployment-camera stills: "fixed_still" / "wrist_still" -> PNG or JPEG bytes, stored at
    still_key(job_id, name)). With `video_limits` (the API's), the video is probed in a bounded
    child process against them; without (embedded runs of local files), in this process with
    the default limits. Raises LimitExceeded (checked before the probe: nothing stored),
    NotAVideoError, IdempotencyConflict, StorageError or BrokerUnavailable; on any failure
    nothing is kept. `objects` (part -> UploadedObject, checked by check_object_parts) are
    stored at object_part_key; each object video is one shard of the `object` stage."""
    # The stills' bytes are part of the request: the same key with other stills is a conflict.
    still_shas = {name: hashlib.sha256(data).hexdigest() for name, data in (stills or {}).items()}
    objects = dict(objects or {})
    still_shas |= {part: upload.sha256 for part, upload in objects.items()}
    fingerprint = request_fingerprint(manifest, video.sha256, still_shas)
    if idempotency_key:
        existing = _idempotent_job(rt, tenant_id, idempotency_key, fingerprint)
        if existing:
            return SubmitResult(existing, created=False)

    videos = sum(upload.kind == "video" for upload in objects.values())
    nodes = dag if dag is not None else plan_job_dag(manifest.generation, object_videos=videos)
    with rt.session() as s:  # before the probe and any stored byte or row
        check_limits(s, rt.settings, tenant_id=tenant_id, manifest=manifest, nodes=nodes)
    probe = (
        probe_video(video.path)
        if video_limits is None
        else probe_video_isolated(video.path, video_limits)
    )
    job_id = new_id()
    upload_key = f"uploads/{tenant_id}/{job_id}/{_safe_filename(video.filename)}"
    rt.store.put_file(upload_key, video.path)
    try:
        for name, data in (stills or {}).items():
            rt.store.put_bytes(still_key(job_id, name), data)
        for part, upload in sorted(objects.items()):
            rt.store.put_file(object_part_key(tenant_id, job_id, part, upload.format), upload.path)
    except BaseException:
        _discard_objects(rt, job_id, upload_key, tenant_id=tenant_id)
        raise
    return _record_and_enqueue(
        rt,
        enqueue,
        owned_upload_key=upload_key,
        job_id=job_id,
        tenant_id=tenant_id,
        manifest=manifest,
        nodes=nodes,
        upload_key=upload_key,
        filename=video.filename,
        size=video.size,
        sha256=video.sha256,
        probe=probe.to_dict(),
        idempotency_key=idempotency_key,
        fingerprint=fingerprint,
    )


def submit_job_from_upload(
    rt,
    *,
    tenant_id: str,
    manifest: WorkspaceManifest,
    video: StoredUpload,
    stills: Mapping[str, StoredUpload] | None = None,
    idempotency_key: str | None = None,
    enqueue: Callable[[list[ShardRef]], None],
    dag: list[DagNode] | None = None,
    on_created: Callable[[Session, str], None] | None = None,
    objects: Mapping[str, StoredUpload] | None = None,
) -> SubmitResult:
    """Creates a job from a video stored by POST /v1/uploads, with deployment stills that are
    uploads too ("fixed_still" / "wrist_still" -> image upload). The video is not copied: the
    job reads it at the upload's key, which many jobs may share; each still is copied to
    still_key(job_id, name), so jobs of one video can have different stills.
    `on_created(session, job_id)` runs inside the job's own transaction. Raises LimitExceeded
    (before anything is copied), IdempotencyConflict, StorageError or BrokerUnavailable; on
    failure no job row and no copied still is kept (the uploads stay: they are shared).
    `objects` (part "object_mesh.<name>" / "object_video.<name>" -> a mesh / video upload,
    checked by check_object_names; a mesh upload passed check_uploaded_mesh when stored) are
    copied to object_part_key like the parts of a multipart job."""
    stills = dict(stills or {})
    objects = dict(objects or {})
    shas = {name: still.sha256 for name, still in stills.items()}
    shas |= {part: upload.sha256 for part, upload in objects.items()}
    fingerprint = request_fingerprint(manifest, video.sha256, shas)
    if idempotency_key:
        existing = _idempotent_job(rt, tenant_id, idempotency_key, fingerprint)
        if existing:
            return SubmitResult(existing, created=False)
    videos = sum(part.startswith("object_video.") for part in objects)
    nodes = dag if dag is not None else plan_job_dag(manifest.generation, object_videos=videos)
    with rt.session() as s:  # before any still is copied or row written
        check_limits(s, rt.settings, tenant_id=tenant_id, manifest=manifest, nodes=nodes)
    job_id = new_id()
    try:
        for name, still in stills.items():  # a still is at most MAX_STILL_BYTES (20 MiB)
            rt.store.put_bytes(still_key(job_id, name), rt.store.get_bytes(still.key))
        for part, upload in sorted(objects.items()):  # server-side copies: the job owns them
            fmt = upload.probe.get("format") or upload.probe.get("container") or upload.kind
            rt.store.copy(upload.key, object_part_key(tenant_id, job_id, part, fmt))
    except BaseException:
        _discard_objects(rt, job_id, None, tenant_id=tenant_id)
        raise
    return _record_and_enqueue(
        rt,
        enqueue,
        owned_upload_key=None,  # the upload is shared by its jobs: it stays
        job_id=job_id,
        tenant_id=tenant_id,
        manifest=manifest,
        nodes=nodes,
        upload_key=video.key,
        filename=video.filename,
        size=video.size,
        sha256=video.sha256,
        probe=video.probe,
        idempotency_key=idempotency_key,
        fingerprint=fingerprint,
        on_created=on_created,
    )


def _record_and_enqueue(
    rt,
    enqueue: Callable[[list[ShardRef]], None],
    *,
    owned_upload_key: str | None,
    **records,
) -> SubmitResult:
    """The job's rows (see _create_job_records), then its ready shards to the broker. On any
    failure the job's objects (its stills, and the video when this job owns it) and rows go;
    a concurrent request with the same idempotency key that won the race is returned."""
    job_id, tenant_id = records["job_id"], records["tenant_id"]
    try:
        ready = _create_job_records(rt, **records)
    except IntegrityError:
        _discard_objects(rt, job_id, owned_upload_key, tenant_id=tenant_id)
        key = records.get("idempotency_key") or ""
        existing = _idempotent_job(rt, records["tenant_id"], key, records["fingerprint"])
        if existing:  # a concurrent request with the same key won the race
            return SubmitResult(existing, created=False)
        raise
    except BaseException:
        _discard_objects(rt, job_id, owned_upload_key, tenant_id=tenant_id)
        raise
    try:
        enqueue(ready)
    except Exception as exc:
        _discard_job(rt, job_id, owned_upload_key, tenant_id=tenant_id)
        raise BrokerUnavailable(f"message broker unavailable: {exc}") from exc
    return SubmitResult(job_id, created=True)


def _create_job_records(
    rt,
    *,
    job_id: str,
    tenant_id: str,
    manifest: WorkspaceManifest,
    nodes: list[DagNode],
    upload_key: str,
    filename: str,
    size: int,
    sha256: str,
    probe: dict[str, Any],
    idempotency_key: str | None,
    fingerprint: str,
    on_created: Callable[[Session, str], None] | None = None,
) -> list[ShardRef]:
    """The job's rows, its idempotency key and what on_created adds, in one transaction;
    returns the shards to enqueue. Raises IntegrityError when the key was taken meanwhile."""
    with rt.session() as s:
        # Again under a lock on the tenant: concurrent submissions cannot both take the last room.
        check_limits(s, rt.settings, tenant_id=tenant_id, manifest=manifest, nodes=nodes, lock=True)
        _, ready = orchestrator.create_job(
            s,
            job_id=job_id,
            tenant_id=tenant_id,
            manifest=manifest.model_dump(mode="json"),
            dag=nodes,
            upload_key=upload_key,
            upload_filename=_stored_filename(filename),
            upload_size=size,
            upload_sha256=sha256,
            video_probe=probe,
            human_costs=human_costs_at_submission(manifest, float(probe.get("duration_s", 0.0))),
            max_inflight=rt.settings.max_inflight_shards,
        )
        if idempotency_key:
            repo.save_idempotency_key(
                s,
                tenant_id=tenant_id,
                key=idempotency_key,
                request_sha256=fingerprint,
                job_id=job_id,
            )
        if on_created is not None:
            on_created(s, job_id)
    return ready


def check_limits(
    session: Session,
    settings,
    *,
    tenant_id: str,
    manifest: WorkspaceManifest,
    nodes: list[DagNode],
    lock: bool = False,
) -> None:
    """Raises LimitExceeded (422 per-job, 429 rate/concurrency) when the tenant may not have
    this job now; a few aggregate queries, whatever the job's size."""
    limits = repo.tenant_limits(
        session, tenant_id=tenant_id, defaults=TenantLimits.defaults_from(settings), lock=lock
    )
    shards = sum(n.shards for n in nodes)
    check_job_size(limits, demos=manifest.generation.target_demos, shards=shards)
    usage = repo.tenant_usage(session, tenant_id=tenant_id, now=utcnow())
    check_tenant_usage(limits, usage, new_shards=shards)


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


def still_key(job_id: str, name: str) -> str:
    """Where job `job_id`'s deployment-camera still `name` ("fixed_still", "wrist_still")
    lives: with the job's other objects, never shared with another job."""
    return f"{_stills_prefix(job_id)}{name}"


def _stills_prefix(job_id: str) -> str:
    return f"jobs/{job_id}/stills/"


def _discard_objects(
    rt, job_id: str, upload_key: str | None, *, tenant_id: str | None = None
) -> None:
    """Deletes what a job that was not kept stored: its stills, its object parts (with
    `tenant_id`, or with an owned upload) and, when the job owns it (not a shared upload), its
    video."""
    try:
        if tenant_id is not None:
            rt.store.delete_prefix(object_parts_prefix(tenant_id, job_id))
        if upload_key is not None:
            rt.store.delete(upload_key)
            folder = upload_key.rsplit("/", 1)[0]
            if folder.endswith(f"/{job_id}"):  # the job's own uploads: its object parts too
                rt.store.delete_prefix(f"{folder}/objects/")
        rt.store.delete_prefix(_stills_prefix(job_id))
    except Exception as exc:  # the orphan stays; logged so an operator can remove it
        log.error("could not delete orphaned objects of job %s: %s", job_id, exc)


def _discard_job(rt, job_id: str, upload_key: str | None, *, tenant_id: str | None = None) -> None:
    """Deletes a job that could not be enqueued, its stills, and its upload when the job owns
    it."""
    try:
        with rt.session() as s:
            s.execute(delete(Job).where(Job.id == job_id))
    except Exception as exc:
        log.error("could not delete job %s after a broker failure: %s", job_id, exc)
    _discard_objects(rt, job_id, upload_key, tenant_id=tenant_id)
