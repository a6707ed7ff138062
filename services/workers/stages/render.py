"""Adapter of the `render` stage: shard r renders accepted episodes [r * E, (r + 1) * E)
(E = EPISODES_PER_RENDER_SHARD) of the first target_demos accepted augmentation trials (trial
order) into a LeRobot sub-dataset at jobs/{job}/render/{r}/{dataset/, episodes.json}."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import torch

from services.core.dag import EPISODES_PER_RENDER_SHARD
from services.core.errors import StageError
from services.core.robot import RobotConfig
from services.core.scene import SceneDescription
from services.dataset import render
from services.planner.tamp.demos import SourceDemo
from services.reconstruction.decompose import load_decomposition
from services.renderer.compose import SceneSplats, fallback_scene_splats
from services.robots import get_robot
from services.workers.job_objects import captured_object_splats
from services.workers.registry import ShardContext, ShardOutcome, register_stage
from services.workers.stages.taskspec import load_scene_and_spec

_TRIAL = re.compile(r"jobs/[^/]+/augment/\d+/trials/(\d+)\.npz$")


def accepted_trial_keys(ctx: ShardContext) -> list[str]:
    """Keys of the first target_demos accepted trials in trial order."""
    keys = [k for k in ctx.store.list(f"jobs/{ctx.job_id}/augment/") if _TRIAL.search(k)]
    keys.sort(key=lambda k: int(_TRIAL.search(k).group(1)))
    return keys[: ctx.manifest.generation.target_demos]


@register_stage("render", "Gaussian-splat rendering of accepted episodes into a LeRobot shard")
def run_render(ctx: ShardContext) -> ShardOutcome:
    torch.set_num_threads(1)
    scene, _spec = load_scene_and_spec(ctx)
    keys = accepted_trial_keys(ctx)
    mine = keys[ctx.shard * EPISODES_PER_RENDER_SHARD : (ctx.shard + 1) * EPISODES_PER_RENDER_SHARD]
    if not mine:
        raise StageError(
            f"render shard {ctx.shard}: no accepted episodes for it ({len(keys)} accepted)"
        )
    robot = get_robot(scene.robot.name)
    splats, source, captured = _scene_splats(ctx, scene, robot)
    local = ctx.workdir / "episodes"
    local.mkdir(parents=True, exist_ok=True)
    demos = []
    for key in mine:
        path = local / key.rsplit("/", 1)[1]
        ctx.store.get_file(key, path)
        demos.append(SourceDemo.load(path))

    def progress(done: int, total: int) -> None:
        if done % 20 == 0:
            ctx.progress(done / total, f"{done}/{total} frames")

    inputs = render.RenderInputs(
        splats=splats,
        robot=robot,
        cameras=ctx.manifest.cameras,
        episodes=demos,
        instruction=ctx.manifest.instruction,
        repo_id=f"dream/{ctx.job_id}",
        out_dir=ctx.workdir / "dataset",
    )
    params = render.RenderParams.from_generation(ctx.manifest.generation)
    result = render.run_render(inputs, params, progress=progress)
    (ctx.workdir / "episodes.json").write_text(
        json.dumps([int(_TRIAL.search(k).group(1)) for k in mine]) + "\n"
    )
    ctx.store.delete_prefix(ctx.key() + "/")
    artifacts = ctx.upload_dir(result.root, "dataset")
    artifacts.append(ctx.store.put_file(ctx.key("episodes.json"), ctx.workdir / "episodes.json"))
    return ShardOutcome(
        artifacts=artifacts,
        metrics={
            "episodes": result.episodes,
            "frames": result.frames,
            "first_episode": ctx.shard * EPISODES_PER_RENDER_SHARD,
            "splats": source,
            **({"captured_splats": captured} if captured else {}),
        },
    )


def _scene_splats(
    ctx: ShardContext, scene: SceneDescription, robot: RobotConfig
) -> tuple[SceneSplats, str, dict[str, int]]:
    """The decomposed reconstruction (jobs/{job}/decompose/0/) when the job has one, else
    splats from meshes (a DAG without reconstruction, e.g. in tests); an object reconstructed
    from its own video (the `object` stage) is drawn with that splat in either case. Also
    returns those objects' Gaussian counts by name (the render metrics' captured_splats)."""
    # First: it registers the job's uploaded objects, which the mesh fallback samples.
    uploads = any(o.asset.startswith("upload:") for o in scene.objects)
    captured = captured_object_splats(ctx, scene) if uploads else {}
    prefix = f"jobs/{ctx.job_id}/decompose/0/"
    if ctx.store.list(prefix):
        dest = ctx.workdir / "assets"
        ctx.download_prefix(prefix, dest)
        splats, source = load_decomposition(dest), "reconstruction"
    else:
        splats, source = fallback_scene_splats(scene, robot), "mesh fallback"
    if captured:  # `source` stays a key of the dataset card's RENDERERS
        splats = replace(splats, objects={**splats.objects, **captured})
    counts = {name: int(g.means.shape[0]) for name, g in captured.items()}
    return splats, source, counts
