"""Adapter of the `augment` stage: shard a downloads every tamp shard's source demos, runs
trials [a * T, (a + 1) * T) (T = generation.augment_trials_per_shard) and uploads
jobs/{job}/augment/{a}/{trials/*.npz, report.json, params.json}. Its metrics (trials,
accepted) let the orchestrator add shards until the job's target is accepted."""

from __future__ import annotations

import json

from services.core.errors import StageError
from services.workers.registry import ShardContext, ShardOutcome, register_stage


@register_stage("augment", "MimicGen-style augmentation trials with a plausibility filter")
def run_augment(ctx: ShardContext) -> ShardOutcome:
    import torch

    from services.core.scene import SceneDescription
    from services.planner.augment.shards import run_augment_shard
    from services.planner.tamp.shards import load_demos
    from services.planner.taskspec.spec import task_spec_from_json

    torch.set_num_threads(1)
    prefix = ctx.input_prefix("taskspec")
    scene = SceneDescription.model_validate_json(ctx.store.get_bytes(prefix + "scene.json"))
    spec = task_spec_from_json(json.loads(ctx.store.get_bytes(prefix + "spec.json")), scene)
    source_dir = ctx.workdir / "sources"
    source_dir.mkdir(parents=True, exist_ok=True)
    tamp_root = f"jobs/{ctx.job_id}/tamp/"
    keys = sorted(k for k in ctx.store.list(tamp_root) if "/demos/" in k and k.endswith(".npz"))
    for key in keys:
        ctx.store.get_file(key, source_dir / key.rsplit("/", 1)[1])
    sources = load_demos(source_dir)
    if not sources:
        raise StageError("augment: the tamp stage left no source demonstrations")
    from services.core.dag import augment_trials_per_shard

    per_shard = augment_trials_per_shard(ctx.manifest.generation)
    first = ctx.shard * per_shard

    def progress(accepted: int, trials: int) -> None:
        ctx.progress(trials / per_shard, f"{accepted} accepted of {trials} trials")

    out = ctx.workdir / "augment"
    report = run_augment_shard(
        scene,
        spec,
        sources,
        out,
        seed=ctx.manifest.generation.seed,
        first_trial=first,
        trials=per_shard,
        progress=progress,
    )
    ctx.store.delete_prefix(ctx.key() + "/")
    artifacts = ctx.upload_dir(out)
    return ShardOutcome(
        artifacts=artifacts,
        metrics={
            "first_trial": first,
            "trials": report["trials"],
            "accepted": report["accepted"],
            "acceptance_rate": round(report["acceptance_rate"], 4),
            "rejections_by_reason": report["rejections_by_reason"],
            "sources": len(sources),
        },
    )
