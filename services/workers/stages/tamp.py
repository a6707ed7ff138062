"""Adapter of the `tamp` stage: shard k of K loads the scene and task spec written by
`taskspec`, plans its share of the source demonstrations (episode seeds from the job's seed
and the shard index) and uploads jobs/{job}/tamp/{k}/{demos/*.npz, report.json, params.json}.
A shard that finds no feasible plan fails the job with the planner's reasons."""

from __future__ import annotations

import torch

from services.core.errors import StageError
from services.planner.tamp import shards as tamp
from services.workers.registry import ShardContext, ShardOutcome, register_stage
from services.workers.stages.taskspec import load_scene_and_spec


@register_stage("tamp", "plan source demonstrations (skeletons, particles, OMPL, pybullet)")
def run_tamp(ctx: ShardContext) -> ShardOutcome:
    torch.set_num_threads(1)  # a worker process per core scales better than threads here
    scene, spec = load_scene_and_spec(ctx)
    generation = ctx.manifest.generation
    inputs = tamp.TampInputs(
        scene,
        spec,
        ctx.workdir / "tamp",
        shard=ctx.shard,
        shards=ctx.shards,
        total_demos=generation.source_demos,
        seed=generation.seed,
        fps=generation.fps,
    )
    quota = inputs.quota

    def progress(successes: int, attempts: int) -> None:
        ctx.progress(
            min(successes / max(quota, 1), 0.99),
            f"{successes}/{quota} demos from {attempts} episodes",
        )

    result = tamp.run_tamp(inputs, progress=progress)
    report = result.report
    if quota and not result.demos:
        raise StageError(report["message"])
    ctx.store.delete_prefix(ctx.key() + "/")  # a rerun replaces, never adds to, the last one
    artifacts = ctx.upload_dir(inputs.out_dir)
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
