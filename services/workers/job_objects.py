"""A job's uploaded objects (objects[].asset "upload:<name>") on a worker: the stored object
parts, and `register_job_objects`, which makes them known to this process's asset library
(uploaded meshes built in a child process, object captures from the `object` stage's output),
plus the captured objects' splats for rendering."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from services.assets import cache_root, register_asset_from_mesh
from services.assets.library import register_built_asset
from services.assets.uploaded import (
    build_uploaded_asset,
    oriented_mesh_path,
    upload_asset_name,
)
from services.core.errors import ObjectNotFound, StageError
from services.workers.submission import object_parts_prefix


class JobContext(Protocol):
    """What these functions read of a stage's ShardContext (registry.py imports this module,
    so it cannot import registry.py)."""

    job_id: str
    tenant_id: str
    stage: str
    shard: int
    attempt: int
    manifest: Any
    store: Any
    workdir: Path
    stage_shards: dict[str, int]

    def input_prefix(self, stage: str, shard: int = 0) -> str: ...

    def download_prefix(self, prefix: str, dest: Path) -> int: ...


OBJECT_META = "object.json"
SPLAT_NAME = "splat.ply"
MAX_OBJECT_SHARDS = 64  # objects per manifest


@dataclass(frozen=True)
class JobObject:
    """One `upload:<name>` object of a job once registered: the asset name, and the splat
    (object frame, meters, the asset's centring) when it came from an object video."""

    asset: str
    splat: Path | None = None


def object_parts(ctx: JobContext) -> dict[str, str]:
    """The job's object parts: "object_mesh.<name>" / "object_video.<name>" -> stored key."""
    prefix = object_parts_prefix(ctx.tenant_id, ctx.job_id)
    parts = {}
    for key in ctx.store.list(prefix):
        part, _, _fmt = key[len(prefix) :].rpartition(".")
        parts[part] = key
    return parts


def object_videos(ctx: JobContext) -> list[tuple[str, str]]:
    """(name, key) of each object video, sorted by name: shard i of `object` takes the i-th."""
    return sorted(
        (part.removeprefix("object_video."), key)
        for part, key in object_parts(ctx).items()
        if part.startswith("object_video.")
    )


# Uploaded meshes built in this process: (sha256, size_m). The build runs once per process in a
# child (CoACD and open3d cannot share a process); the asset cache keeps it across processes.
_BUILT_MESHES: set[tuple[str, tuple[float, ...]]] = set()


def registered_objects(ctx: JobContext) -> dict[str, JobObject]:
    """register_job_objects, once per shard attempt (the stage wrapper already ran it)."""
    key = (ctx.job_id, ctx.stage, ctx.shard, ctx.attempt)
    if key not in _REGISTERED:
        _REGISTERED.clear()
        _REGISTERED[key] = register_job_objects(ctx)
    return _REGISTERED[key]


_REGISTERED: dict[tuple[str, str, int, int], dict[str, JobObject]] = {}


def captured_object_splats(ctx: JobContext, scene) -> dict:
    """Object name -> the GaussianSet of its object capture (object frame, meters, scaled to
    the scene object's size) for each object of `scene` that came from an object video."""
    import numpy as np

    from services.assets import get_asset
    from services.renderer.gaussians import transform_gaussians
    from services.renderer.ply import read_ply

    captured = {n: o for n, o in registered_objects(ctx).items() if o.splat is not None}
    out = {}
    for obj in scene.objects:
        if obj.name in captured:
            scale = float(get_asset(obj.asset).scale_for(obj.size_m).mean())
            splat = read_ply(captured[obj.name].splat)
            out[obj.name] = transform_gaussians(splat, np.eye(4), scale)
    return out


def register_job_objects(ctx: JobContext) -> dict[str, JobObject]:
    """Registers every `upload:<name>` asset of the job in this process's asset library (under
    that name, replacing what another job of this process registered) and returns them by
    object name. An uploaded mesh is built from its content-addressed local copy; an object
    video's reconstruction (the `object` stage's output) is registered as built."""
    wanted = {o.name: o for o in ctx.manifest.objects if upload_asset_name(o.asset)}
    if not wanted:
        return {}
    parts = object_parts(ctx)
    captures = _captures(ctx) if any(p.startswith("object_video.") for p in parts) else {}
    registered = {}
    for obj_name, obj in wanted.items():
        name = upload_asset_name(obj.asset)
        if f"object_mesh.{name}" in parts:
            key = parts[f"object_mesh.{name}"]
            path, sha = _cached_copy(ctx, key, "uploads", key.rpartition(".")[2])
            size = tuple(float(v) for v in obj.size_m)
            if (sha, size) not in _BUILT_MESHES:
                build_uploaded_asset(obj.asset, path, key.rpartition(".")[2], size)
                _BUILT_MESHES.add((sha, size))
            fmt = key.rpartition(".")[2]
            # the child built it from the same Z-up file: a cache hit
            register_asset_from_mesh(obj.asset, oriented_mesh_path(path, fmt), size)
            registered[obj_name] = JobObject(obj.asset)
        elif name in captures:
            directory = captures[name]
            register_built_asset(obj.asset, directory)
            registered[obj_name] = JobObject(obj.asset, directory / SPLAT_NAME)
        else:
            raise StageError(
                f"object {obj_name!r} names {obj.asset!r}, but the job has neither "
                f"object_mesh.{name} nor a reconstructed object_video.{name}"
            )
    return registered


def _cached_copy(ctx: JobContext, key: str, kind: str, suffix: str) -> tuple[Path, str]:
    """The object at `key` in the local cache, named by its sha256 (content-addressed: shards
    and jobs with the same bytes share it, and it outlives the shard's scratch directory)."""
    scratch = ctx.workdir / f"download-{hashlib.sha256(key.encode()).hexdigest()[:12]}"
    ctx.store.get_file(key, scratch)
    sha = _sha256(scratch)
    target = cache_root() / kind / f"{sha}.{suffix}"
    if not target.is_file():
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(scratch, f"{target}.{os.getpid()}.tmp")
        os.replace(f"{target}.{os.getpid()}.tmp", target)
    return target, sha


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _captures(ctx: JobContext) -> dict[str, Path]:
    """name -> a local directory in the library's built layout for each reconstructed object
    video: visual.obj, collision_NNN.obj and splat.ply recentred on the visual mesh's bounding
    box (the library's asset frame), asset.json."""
    import numpy as np
    import trimesh

    from services.renderer.gaussians import transform_gaussians
    from services.renderer.ply import read_ply, write_ply

    found = {}
    # Outside a job's DAG (an evaluation's context) the shard count is not given: until a gap.
    shards = ctx.stage_shards.get("object", MAX_OBJECT_SHARDS)
    for shard in range(shards):
        prefix = ctx.input_prefix("object", shard)
        try:
            meta = json.loads(ctx.store.get_bytes(prefix + OBJECT_META))
        except ObjectNotFound:  # a shard that has not written its output
            if "object" not in ctx.stage_shards:
                break
            continue
        keys = sorted(ctx.store.list(prefix))
        digest = hashlib.sha256()
        for key in keys:
            digest.update(key[len(prefix) :].encode() + ctx.store.get_bytes(key))
        directory = cache_root() / "captures" / digest.hexdigest()[:24]
        if not (directory / "asset.json").is_file():
            scratch = ctx.workdir / f"capture-{shard}"
            ctx.download_prefix(prefix, scratch)
            built = scratch / "built"
            built.mkdir()
            visual = trimesh.load(scratch / "visual.obj", force="mesh")
            offset = -visual.bounds.mean(axis=0)
            visual.apply_translation(offset)
            visual.export(built / "visual.obj")
            names = []
            for i, piece in enumerate(sorted((scratch / "collision").glob("*.obj"))):
                hull = trimesh.load(piece, force="mesh")
                hull.apply_translation(offset)
                names.append(f"collision_{i:03d}.obj")
                hull.export(built / names[-1])
            shift = np.eye(4)
            shift[:3, 3] = offset
            splat = transform_gaussians(read_ply(scratch / SPLAT_NAME), shift)
            write_ply(splat, built / SPLAT_NAME)
            (built / "asset.json").write_text(
                json.dumps(
                    {
                        "name": meta["name"],
                        "source": f"object capture (job {ctx.job_id}, object shard {shard})",
                        "visual_mesh": "visual.obj",
                        "collision_meshes": names,
                        "native_size_m": [round(float(v), 6) for v in visual.extents],
                        "textured": False,
                    },
                    indent=2,
                )
            )
            directory.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.rename(built, directory)
            except OSError:  # another process registered the same capture first
                if not (directory / "asset.json").is_file():
                    raise
        found[meta["name"]] = directory
    return found
