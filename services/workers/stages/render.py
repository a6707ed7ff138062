"""Adapters of the dataset stages. `render` shard r renders accepted episodes
[r * E, (r + 1) * E) (E = EPISODES_PER_RENDER_SHARD) of the first target_demos accepted
augmentation trials (trial order) into a LeRobot sub-dataset at jobs/{job}/render/{r}/;
`assemble` merges the sub-datasets in shard order and writes the dataset card;
`publish` copies it to datasets/{tenant}/{job}/ and writes the completion manifest last."""

from __future__ import annotations

import json
import re

from services.core.errors import StageError
from services.workers.registry import ShardContext, ShardOutcome, register_stage

_TRIAL = re.compile(r"jobs/[^/]+/augment/\d+/trials/(\d+)\.npz$")


def accepted_trial_keys(ctx: ShardContext) -> list[str]:
    """Keys of the first target_demos accepted trials in trial order."""
    keys = [k for k in ctx.store.list(f"jobs/{ctx.job_id}/augment/") if _TRIAL.search(k)]
    keys.sort(key=lambda k: int(_TRIAL.search(k).group(1)))
    return keys[: ctx.manifest.generation.target_demos]


def _load_scene_and_spec(ctx: ShardContext):
    from services.core.scene import SceneDescription
    from services.planner.taskspec.spec import task_spec_from_json

    prefix = ctx.input_prefix("taskspec")
    scene = SceneDescription.model_validate_json(ctx.store.get_bytes(prefix + "scene.json"))
    spec = task_spec_from_json(json.loads(ctx.store.get_bytes(prefix + "spec.json")), scene)
    return scene, spec


@register_stage("render", "Gaussian-splat rendering of accepted episodes into a LeRobot shard")
def run_render(ctx: ShardContext) -> ShardOutcome:
    import torch

    from services.core.dag import EPISODES_PER_RENDER_SHARD
    from services.dataset.writer import (
        EpisodeRecord,
        dataset_features,
        state_and_action,
        write_dataset,
    )
    from services.planner.tamp.demos import SourceDemo
    from services.renderer.compose import FrameComposer
    from services.robots import get_robot

    torch.set_num_threads(1)
    scene, _spec = _load_scene_and_spec(ctx)
    keys = accepted_trial_keys(ctx)
    mine = keys[ctx.shard * EPISODES_PER_RENDER_SHARD : (ctx.shard + 1) * EPISODES_PER_RENDER_SHARD]
    if not mine:
        raise StageError(
            f"render shard {ctx.shard}: no accepted episodes for it ({len(keys)} accepted)"
        )
    gen = ctx.manifest.generation
    robot = get_robot(scene.robot.name)
    splats, source = _scene_splats(ctx, scene, robot)
    composer = FrameComposer(
        splats,
        robot,
        ctx.manifest.cameras,
        size=(gen.width, gen.height),
        background_rgb=(0.6, 0.6, 0.6),
    )
    local = ctx.workdir / "episodes"
    local.mkdir(parents=True, exist_ok=True)
    demos = []
    for key in mine:
        path = local / key.rsplit("/", 1)[1]
        ctx.store.get_file(key, path)
        demos.append(SourceDemo.load(path))
    total = sum(len(d) for d in demos)
    done = 0

    def episodes():
        nonlocal done
        for demo in demos:
            state, action = state_and_action(
                demo.arm_q,
                demo.gripper_opening,
                demo.arm_target,
                demo.gripper_command,
                ee_pose=demo.ee_pose,
                action_space=gen.action_space,
            )

            def images(demo=demo):
                nonlocal done
                for i in range(len(demo)):
                    poses = {
                        n: (demo.object_poses[i, j, :3], demo.object_poses[i, j, 3:])
                        for j, n in enumerate(demo.object_names)
                    }
                    yield composer.render_frame(demo.arm_q[i], demo.gripper_opening[i], poses)
                    done += 1
                    if done % 20 == 0:
                        ctx.progress(done / total, f"{done}/{total} frames")

            yield EpisodeRecord(state, action, images(), ctx.manifest.instruction)

    root = ctx.workdir / "dataset"
    repo_id = f"dream/{ctx.job_id}"
    n_eps, n_frames = write_dataset(
        root,
        repo_id,
        fps=gen.fps,
        robot_type=robot.name,
        features=dataset_features(
            gen.width, gen.height, list(robot.arm_joints), action_space=gen.action_space
        ),
        episodes=episodes(),
        vcodec=gen.video_codec,
    )
    (ctx.workdir / "episodes.json").write_text(
        json.dumps([int(_TRIAL.search(k).group(1)) for k in mine]) + "\n"
    )
    ctx.store.delete_prefix(ctx.key() + "/")
    artifacts = ctx.upload_dir(root, "dataset")
    artifacts.append(ctx.store.put_file(ctx.key("episodes.json"), ctx.workdir / "episodes.json"))
    return ShardOutcome(
        artifacts=artifacts,
        metrics={
            "episodes": n_eps,
            "frames": n_frames,
            "first_episode": ctx.shard * EPISODES_PER_RENDER_SHARD,
            "splats": source,
        },
    )


def _scene_splats(ctx: ShardContext, scene, robot):
    """The decomposed reconstruction (jobs/{job}/decompose/0/) when the job has one, else
    splats from meshes (a DAG without reconstruction, e.g. in tests)."""
    from services.renderer.compose import fallback_scene_splats

    prefix = f"jobs/{ctx.job_id}/decompose/0/"
    if ctx.store.list(prefix):
        from services.reconstruction.decompose import load_decomposition

        dest = ctx.workdir / "assets"
        ctx.download_prefix(prefix, dest)
        return load_decomposition(dest), "reconstruction"
    return fallback_scene_splats(scene, robot), "mesh fallback"


@register_stage("assemble", "merge render shards into one LeRobot dataset with its card")
def run_assemble(ctx: ShardContext) -> ShardOutcome:
    import hashlib

    import services
    from services.dataset.assemble import merge_shard_datasets, write_dataset_card

    scene, spec = _load_scene_and_spec(ctx)
    shard_roots = []
    r = 0
    while ctx.store.list(f"jobs/{ctx.job_id}/render/{r}/dataset/"):
        dest = ctx.workdir / f"shard{r:04d}"
        ctx.download_prefix(f"jobs/{ctx.job_id}/render/{r}/dataset/", dest)
        shard_roots.append(dest)
        r += 1
    if not shard_roots:
        raise StageError("assemble: no rendered shard datasets")
    repo_id = f"dream/{ctx.job_id}"
    summary = merge_shard_datasets(shard_roots, repo_id, ctx.workdir / "dataset")
    video = ctx.workdir / "video"
    ctx.store.get_file(ctx.upload_key, video)
    gen = ctx.manifest.generation
    lineage = {
        "job": ctx.job_id,
        "instruction": ctx.manifest.instruction,
        "video_sha256": hashlib.sha256(video.read_bytes()).hexdigest(),
        "scene": json.loads(scene.model_dump_json()),
        "goals": [str(g) for g in spec.goals],
        "rubric": spec.rubric.to_json(),
        "seeds": {"generation": gen.seed},
        "generation": json.loads(gen.model_dump_json()),
        "code_version": getattr(services, "__version__", None) or _package_version(),
        "render_shards": len(shard_roots),
        "renderer": "Gaussian splats (mesh fallback until reconstruction publishes assets)",
    }
    write_dataset_card(summary.root, summary, lineage)
    ctx.store.delete_prefix(ctx.key() + "/")
    artifacts = ctx.upload_dir(summary.root, "dataset")
    return ShardOutcome(
        artifacts=artifacts,
        metrics={"episodes": summary.episodes, "frames": summary.frames, "fps": summary.fps},
    )


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dream")
    except PackageNotFoundError:
        return "unknown"


@register_stage("publish", "copy the dataset to datasets/{tenant}/{job}/, manifest last")
def run_publish(ctx: ShardContext) -> ShardOutcome:
    import hashlib

    from services.dataset.assemble import COMPLETION_MANIFEST

    source = f"jobs/{ctx.job_id}/assemble/0/dataset/"
    dest = f"datasets/{ctx.tenant_id}/{ctx.job_id}/"
    ctx.store.delete_prefix(dest)
    local = ctx.workdir / "dataset"
    n = ctx.download_prefix(source, local)
    if not n:
        raise StageError("publish: the assembled dataset is missing")
    files, artifacts = [], []
    for path in sorted(p for p in local.rglob("*") if p.is_file()):
        rel = path.relative_to(local).as_posix()
        artifacts.append(ctx.store.put_file(dest + rel, path))
        files.append(
            {
                "path": rel,
                "size": path.stat().st_size,
                "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
            }
        )
    info = json.loads((local / "meta" / "info.json").read_text())
    manifest = {
        "repo_id": f"dream/{ctx.job_id}",
        "prefix": dest,
        "episodes": info.get("total_episodes"),
        "frames": info.get("total_frames"),
        "fps": info.get("fps"),
        "files": files,
    }
    # Written last: a reader that sees it knows every file above is in place.
    artifacts.append(
        ctx.store.put_bytes(
            dest + COMPLETION_MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode()
        )
    )
    return ShardOutcome(
        artifacts=artifacts,
        metrics={"prefix": dest, "episodes": manifest["episodes"], "frames": manifest["frames"]},
    )
