"""The render stage: accepted episodes rendered through the Gaussian-splat frame composer
(fixed + wrist cameras) and written as one LeRobot shard dataset with lerobot's writer, with
the objects' poses per frame and each episode's trial, seed and initial layout."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt

from services.core.manifest import Cameras, Generation
from services.core.robot import RobotConfig
from services.dataset.writer import (
    ActionSpace,
    EpisodeRecord,
    dataset_features,
    state_and_action,
    write_dataset,
)
from services.renderer.compose import FrameComposer, SceneSplats

# Grey behind the splats where nothing was reconstructed (a neutral studio backdrop).
BACKGROUND_RGB = (0.6, 0.6, 0.6)


class RenderableEpisode(Protocol):
    """What rendering needs of a recorded episode (the planner's SourceDemo is one): per frame
    arm_q (T, n) radians, gripper_opening (T,), arm_target (T, n), gripper_command (T,),
    ee_pose (T, 7) xyz + wxyz, object_poses (T, O, 7) in object_names order; episode (the
    trial index), seed (its seed sequence) and initial_poses (O, 7) the settled layout it
    started from; robot base frame, meters."""

    episode: int
    seed: Sequence[int]
    initial_poses: npt.NDArray[np.float64]
    arm_q: npt.NDArray[np.float64]
    arm_target: npt.NDArray[np.float64]
    gripper_command: npt.NDArray[np.float64]
    gripper_opening: npt.NDArray[np.float64]
    ee_pose: npt.NDArray[np.float64]
    object_names: tuple[str, ...]
    object_poses: npt.NDArray[np.float64]

    def __len__(self) -> int: ...


@dataclass(frozen=True)
class RenderParams:
    """Image size (pixels), frame rate, action space and video codec of the dataset;
    environment_state: write the objects' poses per frame (`observation.environment_state`)."""

    width: int
    height: int
    fps: int
    action_space: ActionSpace
    video_codec: str
    environment_state: bool = True

    @classmethod
    def from_generation(cls, generation: Generation) -> RenderParams:
        return cls(
            width=generation.width,
            height=generation.height,
            fps=generation.fps,
            action_space=generation.action_space,
            video_codec=generation.video_codec,
            environment_state=generation.environment_state,
        )


@dataclass(frozen=True)
class RenderInputs:
    """The scene's splats (reconstructed or from meshes), the robot and the cameras, the
    episodes to render in dataset order, their task string, and the dataset's id and root
    (replaced if present)."""

    splats: SceneSplats
    robot: RobotConfig
    cameras: Cameras
    episodes: Sequence[RenderableEpisode]
    instruction: str
    repo_id: str
    out_dir: Path


@dataclass(frozen=True)
class RenderResult:
    """The written shard dataset: its root, episodes and frames."""

    root: Path
    episodes: int
    frames: int


def run_render(
    inputs: RenderInputs,
    params: RenderParams,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> RenderResult:
    """Render every episode's frames and write them with their state and action rows as a
    LeRobot dataset at inputs.out_dir; progress(done, total) after each frame."""
    composer = FrameComposer(
        inputs.splats,
        inputs.robot,
        inputs.cameras,
        size=(params.width, params.height),
        background_rgb=BACKGROUND_RGB,
        static_background=True,  # the fixed camera's background rendered once per shard
        images_only=True,  # the float32 vectorised blend (`render`'s images_only)
    )
    total = sum(len(d) for d in inputs.episodes)
    done = 0

    def images(demo: RenderableEpisode) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        nonlocal done
        for i in range(len(demo)):
            poses = {
                n: (demo.object_poses[i, j, :3], demo.object_poses[i, j, 3:])
                for j, n in enumerate(demo.object_names)
            }
            yield composer.render_frame(demo.arm_q[i], demo.gripper_opening[i], poses)
            done += 1
            if progress is not None:
                progress(done, total)

    def episodes() -> Iterator[EpisodeRecord]:
        for demo in inputs.episodes:
            state, action = state_and_action(
                demo.arm_q,
                demo.gripper_opening,
                demo.arm_target,
                demo.gripper_command,
                ee_pose=demo.ee_pose,
                action_space=params.action_space,
            )
            n_objects = len(demo.object_names)
            yield EpisodeRecord(
                state,
                action,
                images(demo),
                inputs.instruction,
                environment_state=(
                    np.asarray(demo.object_poses, np.float32).reshape(len(demo), 7 * n_objects)
                    if params.environment_state
                    else None
                ),
                metadata=episode_metadata(demo),
            )

    n_eps, n_frames = write_dataset(
        inputs.out_dir,
        inputs.repo_id,
        fps=params.fps,
        robot_type=inputs.robot.name,
        features=dataset_features(
            params.width,
            params.height,
            list(inputs.robot.arm_joints),
            action_space=params.action_space,
            object_names=_object_names(inputs.episodes) if params.environment_state else (),
        ),
        episodes=episodes(),
        vcodec=params.video_codec,
    )
    return RenderResult(Path(inputs.out_dir), n_eps, n_frames)


def episode_metadata(demo: RenderableEpisode) -> dict:
    """A recorded episode's row of DREAM metadata: its trial index, seed sequence and initial
    layout (each object's settled pose xyz + wxyz, the first arm configuration in radians and
    the gripper command, 1 open .. 0 closed), what a replay starts from."""
    return {
        "trial": int(demo.episode),
        "seed": [int(v) for v in demo.seed],
        "initial_layout": {
            "objects": {
                name: [float(v) for v in demo.initial_poses[j]]
                for j, name in enumerate(demo.object_names)
            },
            "arm_q": [float(v) for v in demo.arm_q[0]],
            "gripper_command": float(demo.gripper_command[0]),
        },
    }


def _object_names(episodes: Sequence[RenderableEpisode]) -> tuple[str, ...]:
    names = {tuple(d.object_names) for d in episodes}
    if len(names) != 1:
        raise ValueError(f"episodes disagree on their objects: {sorted(names)}")
    return names.pop()


__all__ = [
    "BACKGROUND_RGB",
    "RenderInputs",
    "RenderParams",
    "RenderResult",
    "episode_metadata",
    "run_render",
]
