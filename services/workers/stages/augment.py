"""Adapter of the `augment` stage: shard a downloads every tamp shard's source demos, runs
trials [a * T, (a + 1) * T) (T = generation.augment_trials_per_shard) and uploads
jobs/{job}/augment/{a}/{trials/*.npz, report.json, params.json}. Its metrics (trials,
accepted) let the orchestrator add shards until the job's target is accepted."""

from __future__ import annotations

import torch

from services.core.dag import augment_trials_per_shard
from services.core.errors import StageError
from services.planner.augment import shards as augment
from services.planner.tamp.shards import load_demos
from services.workers.registry import ShardContext, ShardOutcome, register_stage
from services.workers.stages.taskspec import load_scene_and_spec


@register_stage("augment", "MimicGen-style augmentation trials with a plausibility filter")
def run_augment(ctx: ShardContext) -> ShardOutcome:
    torch.set_num_threads(1)
    scene, spec = load_scene_and_spec(ctx)
    source_dir = ctx.workdir / "sources"
    source_dir.mkdir(parents=True, exist_ok=True)
    tamp_root = f"jobs/{ctx.job_id}/tamp/"
    keys = sorted(k for k in ctx.store.list(tamp_root) if "/demos/" in k and k.endswith(".npz"))
    for key in keys:
        ctx.store.get_file(key, source_dir / key.rsplit("/", 1)[1])
    sources = load_demos(source_dir)
    if not sources:
        raise StageError("augment: the tamp stage left no source demonstrations")
    inputs = augment.AugmentInputs(
        scene,
        spec,
        sources,
        ctx.workdir / "augment",
        shard=ctx.shard,
        trials_per_shard=augment_trials_per_shard(ctx.manifest.generation),
        seed=ctx.manifest.generation.seed,
    )

    def progress(accepted: int, trials: int) -> None:
        ctx.progress(trials / inputs.trials_per_shard, f"{accepted} accepted of {trials} trials")

    report = augment.run_augment(inputs, progress=progress).report
    ctx.store.delete_prefix(ctx.key() + "/")
    artifacts = ctx.upload_dir(inputs.out_dir)
    return ShardOutcome(
        artifacts=artifacts,
        metrics={
            "first_trial": inputs.first_trial,
            "trials": report["trials"],
            "accepted": report["accepted"],
            "acceptance_rate": round(report["acceptance_rate"], 4),
            "rejections_by_reason": report["rejections_by_reason"],
            "sources": len(sources),
        },
    )
