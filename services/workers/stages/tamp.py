"""Adapter of the `tamp` stage: shard k of K loads the scene and task spec written by
`taskspec`, plans its share of the source demonstrations (episode seeds from the job's seed
and the shard index) and uploads jobs/{job}/tamp/{k}/{demos/*.npz, report.json, params.json}.
A shard that finds no feasible plan fails the job with the planner's reasons."""

from __future__ import annotations

import json

from services.core.errors import StageError
from services.workers.registry import ShardContext, ShardOutcome, register_stage


@register_stage("tamp", "plan source demonstrations (skeletons, particles, OMPL, pybullet)")
def run_tamp(ctx: ShardContext) -> ShardOutcome:
    import torch

    from services.core.scene import SceneDescription
    from services.planner.tamp.shards import run_tamp_shard, shard_quota
    from services.planner.taskspec.spec import task_spec_from_json

    torch.set_num_threads(1)  # a worker process per core scales better than threads here
    prefix = ctx.input_prefix("taskspec")
    scene = SceneDescription.model_validate_json(ctx.store.get_bytes(prefix + "scene.json"))
    spec = task_spec_from_json(json.loads(ctx.store.get_bytes(prefix + "spec.json")), scene)
    generation = ctx.manifest.generation
    quota = shard_quota(generation.source_demos, ctx.shards, ctx.shard)

    def progress(successes: int, attempts: int) -> None:
        ctx.progress(
            min(successes / max(quota, 1), 0.99),
            f"{successes}/{quota} demos from {attempts} episodes",
        )

    out = ctx.workdir / "tamp"
    result = run_tamp_shard(
        scene,
        spec,
        out,
        demos=quota,
        seed=generation.seed,
        shard=ctx.shard,
        fps=generation.fps,
        progress=progress,
    )
    report = result.report
    if quota and not result.demos:
        raise StageError(report["message"])
    ctx.store.delete_prefix(ctx.key() + "/")  # a rerun replaces, never adds to, the last one
    artifacts = ctx.upload_dir(out)
    ctx.progress(1.0, f"{len(result.demos)}/{quota} demos")
    return ShardOutcome(
        artifacts=artifacts,
        metrics={
            "requested": quota,
            "demos": len(result.demos),
            "attempts": report["attempts"],
            "success_rate": round(report["success_rate"], 4),
            "failure_reasons": report["failure_reasons"],
            "planning_s_per_valid_demo": report["planning_s_per_valid_demo"],
            "segment_planning_s": report["segment_planning_s"],
        },
    )
