"""Writing rendered episodes as a LeRobot v3.0 dataset with lerobot's own writer
(`LeRobotDataset.create`, `add_frame`, `save_episode`, `finalize`): two camera videos, the
robot state (arm joints + gripper opening), the objects' poses (`observation.environment_state`)
and the action (next arm joint target + gripper command, or an end-effector pose action), one
task string per episode, and DREAM's episode metadata (trial, seed, initial layout)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from services.core.dataset_format import ENVIRONMENT_STATE, EPISODE_METADATA_COLUMNS, POSE_FIELDS
from services.core.stdio import redirect_fd

ActionSpace = Literal["joint", "ee"]
CAMERAS = ("front", "wrist")


@dataclass(frozen=True)
class EpisodeRecord:
    """One episode to write: state (T, n_state) and action (T, n_action) float32 rows and
    an iterator of (front, wrist) uint8 (H, W, 3) images, one pair per row. environment_state
    (T, 7 O) float32: object poses (xyz m + wxyz, robot base frame) when the dataset has that
    feature. metadata: {"trial": int, "seed": [...], "initial_layout": {...}} for the episode's
    row in meta/episodes (every episode of a dataset has it or none does)."""

    state: npt.NDArray[np.float32]
    action: npt.NDArray[np.float32]
    images: Iterator[tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]]
    task: str
    environment_state: npt.NDArray[np.float32] | None = None
    metadata: dict[str, Any] | None = None


def dataset_features(
    width: int,
    height: int,
    joint_names: list[str],
    action_space: ActionSpace = "joint",
    object_names: Sequence[str] = (),
) -> dict:
    """The LeRobot features dict of a DREAM dataset; with object_names, also
    `observation.environment_state`: each object's pose (x y z qw qx qy qz) in that order."""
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
    features = {
        "observation.images.front": dict(video),
        "observation.images.wrist": dict(video),
        "observation.state": {
            "dtype": "float32",
            "shape": (len(state_names),),
            "names": state_names,
        },
        "action": {"dtype": "float32", "shape": (len(action_names),), "names": action_names},
    }
    if object_names:
        names = [f"{o}.{f}" for o in object_names for f in POSE_FIELDS]
        features[ENVIRONMENT_STATE] = {"dtype": "float32", "shape": (len(names),), "names": names}
    return features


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
    with_environment = ENVIRONMENT_STATE in features
    metadata: list[dict[str, Any] | None] = []
    # SVT-AV1 and ffmpeg print to the C-level stderr for every episode.
    with redirect_fd(2):
        for ep in episodes:
            if with_environment and ep.environment_state is None:
                raise ValueError(f"episode {n_eps}: the dataset has {ENVIRONMENT_STATE}")
            for i, (front, wrist) in enumerate(ep.images):
                frame = {
                    "observation.images.front": front,
                    "observation.images.wrist": wrist,
                    "observation.state": ep.state[i],
                    "action": ep.action[i],
                    "task": ep.task,
                }
                if with_environment:
                    frame[ENVIRONMENT_STATE] = np.asarray(ep.environment_state[i], np.float32)
                ds.add_frame(frame)
                n_frames += 1
            ds.save_episode()
            metadata.append(ep.metadata)
            n_eps += 1
        ds.finalize()
    if any(m is not None for m in metadata):
        if any(m is None for m in metadata):
            raise ValueError("episode metadata: every episode has it or none does")
        _write_episode_metadata(root, metadata)
    canonical_stats_json(root)
    return n_eps, n_frames


def _write_episode_metadata(root: Path, metadata: list[dict[str, Any]]) -> None:
    """Add the EPISODE_METADATA_COLUMNS to lerobot's episode parquet files (by episode_index),
    as JSON text: aggregate_datasets carries extra columns through unchanged."""
    import pandas as pd

    for path in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        df = pd.read_parquet(path)
        for key, column in EPISODE_METADATA_COLUMNS.items():
            df[column] = [
                json.dumps(metadata[int(i)][key], sort_keys=True) for i in df["episode_index"]
            ]
        df.to_parquet(path)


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
