"""Adapter of the `assemble` stage: the render shards' sub-datasets (jobs/{job}/render/{r}/
dataset/, every shard of the DAG in shard order) and the uploaded video in, one LeRobot dataset
of exactly target_demos episodes with its card out (jobs/{job}/assemble/0/dataset/), after the
replay gate: generation.replay_check_episodes of its episodes replayed in the twin."""

from __future__ import annotations

from services.core.errors import StageError
from services.dataset import assemble
from services.robots import get_robot
from services.training.evaluate import Twin
from services.training.replay import ReplayGate, replay_gate
from services.workers.registry import ShardContext, ShardOutcome, register_stage
from services.workers.stages.render import _scene_splats
from services.workers.stages.taskspec import load_scene_and_spec


@register_stage("assemble", "merge render shards into one LeRobot dataset with its card")
def run_assemble(ctx: ShardContext) -> ShardOutcome:
    shard_roots = []
    render_shards = ctx.stage_shards.get("render", 0)
    if render_shards <= 0:
        raise StageError("assemble: the job's DAG has no render shards")
    for r in range(render_shards):  # every shard of the DAG, never "as far as they go"
        dest = ctx.workdir / f"shard{r:04d}"
        if ctx.download_prefix(f"jobs/{ctx.job_id}/render/{r}/dataset/", dest) == 0:
            raise StageError(
                f"assemble: render shard {r} of {render_shards} left no dataset; "
                "refusing to publish a short dataset"
            )
        shard_roots.append(dest)
    scene, spec = load_scene_and_spec(ctx)
    video = ctx.workdir / "video"
    ctx.store.get_file(ctx.upload_key, video)
    splats, source, _ = _scene_splats(ctx, scene, get_robot(scene.robot.name))
    check_episodes = ctx.manifest.generation.replay_check_episodes

    def replay_check(root) -> ReplayGate:
        features, fps = Twin.read_features(root)
        twin = Twin(
            scene,
            spec.rubric,
            splats,
            ctx.manifest.cameras,
            features,
            fps,
            ctx.manifest.instruction,
        )
        return replay_gate(twin, root, sample=check_episodes)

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
            splats=source,
            replay_check=replay_check if check_episodes > 0 else None,
        )
    )
    target = ctx.manifest.generation.target_demos
    if summary.episodes != target:
        raise StageError(
            f"assemble: the render shards hold {summary.episodes} episodes, the job asked for "
            f"{target}; refusing to publish a dataset of the wrong size"
        )
    ctx.store.delete_prefix(ctx.key() + "/")
    artifacts = ctx.upload_dir(summary.root, "dataset")
    return ShardOutcome(
        artifacts=artifacts,
        metrics={"episodes": summary.episodes, "frames": summary.frames, "fps": summary.fps},
    )
