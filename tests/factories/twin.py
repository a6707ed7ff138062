"""A small job twin for the closed-loop evaluator's tests: the block_into_bowl example's scene
and rubric, two planned source demos (seeded, cached per process), rendered by the render stage
into a tiny LeRobot dataset from splats sampled from the meshes (as the mesh fallback, sparser
for speed), and a copy with its actions shifted by a frame (what the replay gate must catch)."""

from __future__ import annotations

import shutil
import tempfile
from functools import cache
from pathlib import Path

import numpy as np

from services.core.manifest import WorkspaceManifest, parse_manifest
from services.core.scene import SceneDescription
from services.dataset import render
from services.planner.tamp.demos import SourceDemo, TampParams, generate_source_demos
from services.planner.tamp.particles import ParticleParams
from services.planner.taskspec.spec import TaskSpec, build_task_spec
from services.renderer.compose import (
    SceneSplats,
    object_gaussians,
    robot_rig_from_meshes,
    support_gaussians,
)
from services.robots import get_robot
from services.scene.compose import compose_scene
from services.training.evaluate import Twin
from tests.factories.paths import EXAMPLES

SIZE = (32, 24)


@cache
def example() -> tuple[WorkspaceManifest, SceneDescription, TaskSpec]:
    manifest = parse_manifest((EXAMPLES / "block_into_bowl" / "manifest.json").read_text())
    scene = compose_scene(manifest)
    return manifest, scene, build_task_spec(manifest.instruction, scene, translator="offline")


@cache
def source_demos(n: int = 2, seed: int = 11) -> tuple[SourceDemo, ...]:
    _, scene, spec = example()
    fast = TampParams(particles=ParticleParams(particles=300))
    demos, _ = generate_source_demos(scene, spec, demos=n, seed=seed, params=fast)
    assert len(demos) == n
    return tuple(demos)


@cache
def splats() -> SceneSplats:
    """fallback_scene_splats' parts at a few thousand Gaussians instead of ~100k."""
    _, scene, _ = example()
    return SceneSplats(
        background=support_gaussians(scene, spacing_m=0.05),
        rig=robot_rig_from_meshes(get_robot(scene.robot.name), spacing_m=0.03, hand_spacing_m=0.01),
        objects={
            o.name: object_gaussians(o, spacing_m=0.01, seed=i) for i, o in enumerate(scene.objects)
        },
    )


def shift_actions(src: Path, dst: Path, frames: int = 1) -> Path:
    """A copy of the dataset at src whose action rows are `frames` ahead of their
    observations within each episode (the last row repeated): the off-by-one to catch."""
    import pandas as pd

    dst = Path(dst)
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    for path in sorted((dst / "data").rglob("*.parquet")):
        df = pd.read_parquet(path)
        for _, rows in df.groupby("episode_index"):
            order = rows.sort_values("frame_index").index.to_numpy()
            ahead = order[np.minimum(np.arange(len(order)) + frames, len(order) - 1)]
            df.loc[order, "action"] = pd.Series(list(df.loc[ahead, "action"]), index=order)
        df.to_parquet(path)
    return dst


def render_twin_dataset(
    root: Path,
    demos: tuple[SourceDemo, ...] | None = None,
    *,
    size: tuple[int, int] = SIZE,
    environment_state: bool = True,
) -> Path:
    """Render `demos` (default source_demos()) into a LeRobot dataset at root (replaced)."""
    manifest, scene, _ = example()
    demos = source_demos() if demos is None else demos
    render.run_render(
        render.RenderInputs(
            splats=splats(),
            robot=get_robot(scene.robot.name),
            cameras=manifest.cameras,
            episodes=list(demos),
            instruction=manifest.instruction,
            repo_id="dream/twin",
            out_dir=Path(root),
        ),
        render.RenderParams(
            *size,
            fps=20,
            action_space="joint",
            video_codec="h264",
            environment_state=environment_state,
        ),
    )
    return Path(root)


def make_twin(dataset_root: Path) -> Twin:
    """The twin of a dataset rendered by render_twin_dataset."""
    manifest, scene, spec = example()
    features, fps = Twin.read_features(dataset_root)
    return Twin(scene, spec.rubric, splats(), manifest.cameras, features, fps, manifest.instruction)


@cache
def twin_dataset() -> Path:
    """render_twin_dataset() once per process (the evaluator's test modules share it), in a
    temporary folder of its own."""
    return render_twin_dataset(Path(tempfile.mkdtemp(prefix="dream-twin-")) / "ds")
