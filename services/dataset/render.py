"""The render stage: accepted episodes rendered through the Gaussian-splat frame composer
(fixed + wrist cameras) and written as one LeRobot shard dataset with lerobot's writer."""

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
    ee_pose (T, 7) xyz + wxyz, object_poses (T, O, 7) in object_names order; robot base
    frame, meters."""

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
    """Image size (pixels), frame rate, action space and video codec of the dataset."""

    width: int
    height: int
    fps: int
    action_space: ActionSpace
    video_codec: str

    @classmethod
    def from_generation(cls, generation: Generation) -> RenderParams:
        return cls(
            width=generation.width,
            height=generation.height,
            fps=generation.fps,
            action_space=generation.action_space,
            video_codec=generation.video_codec,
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
            yield EpisodeRecord(state, action, images(demo), inputs.instruction)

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
        ),
        episodes=episodes(),
        vcodec=params.video_codec,
    )
    return RenderResult(Path(inputs.out_dir), n_eps, n_frames)


__all__ = ["BACKGROUND_RGB", "RenderInputs", "RenderParams", "RenderResult", "run_render"]
