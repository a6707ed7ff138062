"""Adapter of the `assemble` stage: the render shards' sub-datasets (jobs/{job}/render/{r}/
dataset/, in shard order) and the uploaded video in, one LeRobot dataset with its card out
(jobs/{job}/assemble/0/dataset/)."""

from __future__ import annotations

from services.core.errors import StageError
from services.dataset import assemble
from services.workers.registry import ShardContext, ShardOutcome, register_stage
from services.workers.stages.taskspec import load_scene_and_spec


@register_stage("assemble", "merge render shards into one LeRobot dataset with its card")
def run_assemble(ctx: ShardContext) -> ShardOutcome:
    scene, spec = load_scene_and_spec(ctx)
    shard_roots = []
    r = 0
    while ctx.store.list(f"jobs/{ctx.job_id}/render/{r}/dataset/"):
        dest = ctx.workdir / f"shard{r:04d}"
        ctx.download_prefix(f"jobs/{ctx.job_id}/render/{r}/dataset/", dest)
        shard_roots.append(dest)
        r += 1
    if not shard_roots:
        raise StageError("assemble: no rendered shard datasets")
    video = ctx.workdir / "video"
    ctx.store.get_file(ctx.upload_key, video)
    summary = assemble.run_assemble(
        assemble.AssembleInputs(
            shard_roots=shard_roots,
            repo_id=f"dream/{ctx.job_id}",
            out_dir=ctx.workdir / "dataset",
            job_id=ctx.job_id,
            instruction=ctx.manifest.instruction,
            video=video,
            scene=scene,
            goals=[str(g) for g in spec.goals],
            rubric=spec.rubric.to_json(),
            generation=ctx.manifest.generation,
        )
    )
    ctx.store.delete_prefix(ctx.key() + "/")
    artifacts = ctx.upload_dir(summary.root, "dataset")
    return ShardOutcome(
        artifacts=artifacts,
        metrics={"episodes": summary.episodes, "frames": summary.frames, "fps": summary.fps},
    )
