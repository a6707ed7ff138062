"""Writing rendered episodes as a LeRobot v3.0 dataset with lerobot's own writer
(`LeRobotDataset.create`, `add_frame`, `save_episode`, `finalize`): two camera videos, the
robot state (arm joints + gripper opening) and the action (next arm joint target + gripper
command, or an end-effector pose action), one task string per episode."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from services.core.stdio import redirect_fd

ActionSpace = Literal["joint", "ee"]
CAMERAS = ("front", "wrist")


@dataclass(frozen=True)
class EpisodeRecord:
    """One episode to write: state (T, n_state) and action (T, n_action) float32 rows and
    an iterator of (front, wrist) uint8 (H, W, 3) images, one pair per row."""

    state: npt.NDArray[np.float32]
    action: npt.NDArray[np.float32]
    images: Iterator[tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]]
    task: str


def dataset_features(
    width: int, height: int, joint_names: list[str], action_space: ActionSpace = "joint"
) -> dict:
    """The LeRobot features dict of a DREAM dataset."""
    video = {
        "dtype": "video",
        "shape": (height, width, 3),
        "names": ["height", "width", "channels"],
    }
    state_names = [*joint_names, "gripper"]
    if action_space == "joint":
        action_names = [*joint_names, "gripper"]
    elif action_space == "ee":
        action_names = ["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"]
    else:
        raise ValueError(f"action_space must be 'joint' or 'ee', got {action_space!r}")
    return {
        "observation.images.front": dict(video),
        "observation.images.wrist": dict(video),
        "observation.state": {
            "dtype": "float32",
            "shape": (len(state_names),),
            "names": state_names,
        },
        "action": {"dtype": "float32", "shape": (len(action_names),), "names": action_names},
    }


def state_and_action(
    arm_q: np.ndarray,
    gripper_opening: np.ndarray,
    arm_target: np.ndarray,
    gripper_command: np.ndarray,
    ee_pose: np.ndarray | None = None,
    action_space: ActionSpace = "joint",
) -> tuple[np.ndarray, np.ndarray]:
    """(state, action) rows of a recorded trajectory: state i = measured joints + gripper
    opening at frame i; action i = the arm target commanded for frame i + 1 (the last row
    repeats its own) + the gripper command, or for "ee" the TCP pose of frame i + 1
    (xyz + wxyz) + the gripper command."""
    n = len(arm_q)
    nxt = np.minimum(np.arange(n) + 1, n - 1)
    state = np.column_stack([arm_q, gripper_opening]).astype(np.float32)
    if action_space == "joint":
        action = np.column_stack([arm_target[nxt], gripper_command[nxt]])
    else:
        if ee_pose is None:
            raise ValueError("an end-effector action space needs ee_pose")
        action = np.column_stack([ee_pose[nxt], gripper_command[nxt]])
    return state, action.astype(np.float32)


def write_dataset(
    root: Path,
    repo_id: str,
    *,
    fps: int,
    robot_type: str,
    features: dict,
    episodes: Iterable[EpisodeRecord],
    vcodec: str = "h264",
) -> tuple[int, int]:
    """Write `episodes` into a new LeRobot dataset at `root` (replaced if it exists, so a
    rerun overwrites and never appends), videos encoded with `vcodec` (lerobot's names:
    h264, hevc, libsvtav1). Returns (episodes, frames)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists():
        shutil.rmtree(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    # Streaming encoding feeds frames to the encoder as they come instead of writing a PNG
    # per frame first: 58 vs 18 frames/s per 640x480 stream measured here.
    ds = LeRobotDataset.create(
        repo_id,
        fps=fps,
        features=features,
        root=root,
        robot_type=robot_type,
        use_videos=True,
        vcodec=vcodec,
        streaming_encoding=True,
    )
    n_eps = n_frames = 0
    # SVT-AV1 and ffmpeg print to the C-level stderr for every episode.
    with redirect_fd(2):
        for ep in episodes:
            for i, (front, wrist) in enumerate(ep.images):
                ds.add_frame(
                    {
                        "observation.images.front": front,
                        "observation.images.wrist": wrist,
                        "observation.state": ep.state[i],
                        "action": ep.action[i],
                        "task": ep.task,
                    }
                )
                n_frames += 1
            ds.save_episode()
            n_eps += 1
        ds.finalize()
    canonical_stats_json(root)
    return n_eps, n_frames


def canonical_stats_json(root: str | Path) -> Path:
    """Rewrite root/meta/stats.json with sorted keys (lerobot's indent kept). lerobot builds the
    feature keys of its aggregated stats from a set, so their order, and the file's bytes,
    changed with PYTHONHASHSEED from one process to the next; the content is the same."""
    path = Path(root) / "meta" / "stats.json"
    stats = json.loads(path.read_text(encoding="utf-8"))
    path.write_text(json.dumps(stats, indent=4, ensure_ascii=False, sort_keys=True))
    return path


__all__ = [
    "CAMERAS",
    "EpisodeRecord",
    "canonical_stats_json",
    "dataset_features",
    "state_and_action",
    "write_dataset",
]
