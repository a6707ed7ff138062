"""Adapter of the `object` stage (queue `reconstruction`): shard i reconstructs the i-th uploaded
object video (object_video.<name>, by name) into jobs/{job}/object/{i}/ (splat.ply, visual.obj,
collision/*.obj, report.json, object.json)."""

from __future__ import annotations

import json
import shutil

from services.assets.uploaded import upload_asset_name
from services.core.errors import DreamError, StageError, TransientError
from services.workers.job_objects import OBJECT_META, object_videos
from services.workers.registry import ShardContext, ShardOutcome, register_stage


@register_stage("object", "an uploaded object video -> the object's splat, visual + collision mesh")
def run_object(ctx: ShardContext) -> ShardOutcome:
    videos = object_videos(ctx)
    if ctx.shard >= len(videos):
        raise StageError(f"object shard {ctx.shard}: the job has {len(videos)} object videos")
    name, key = videos[ctx.shard]
    [spec] = [o for o in ctx.manifest.objects if upload_asset_name(o.asset) == name]
    video = ctx.workdir / key.rsplit("/", 1)[1]
    ctx.store.get_file(key, video)
    # Imported here: the object-capture package is built beside this adapter (issue 21 item 2).
    from services.reconstruction.objects import ObjectParams, reconstruct_object

    out = ctx.workdir / "object"
    out.mkdir()
    try:
        result = reconstruct_object(
            video, tuple(spec.size_m), out, ObjectParams(), progress=ctx.progress
        )
    except TransientError:
        raise
    except DreamError as exc:  # no object separated: the reason says what to film
        raise StageError(f"object {spec.name!r} (object_video.{name}): {exc}") from None
    if not result.passed:
        raise StageError(f"object {spec.name!r} (object_video.{name}): {result.reason}")
    shutil.rmtree(out / "work", ignore_errors=True)  # SfM and training scratch
    (out / OBJECT_META).write_text(json.dumps({"name": name, "object": spec.name}) + "\n")
    report = json.loads(result.report_path.read_text())
    ctx.store.delete_prefix(ctx.key() + "/")
    return ShardOutcome(
        artifacts=ctx.upload_dir(out),
        metrics={
            "object": spec.name,
            "extent_m": list(result.extent_m or ()),
            "gates": report.get("gates", []),
            "timings_s": result.timings_s,
        },
    )
