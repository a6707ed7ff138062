"""Small LeRobot v3.0 datasets written with the dataset stage's writer (services/dataset):
seeded random state/action rows and flat-colour camera frames, for the training tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.dataset.writer import (
    EpisodeRecord,
    dataset_features,
    state_and_action,
    write_dataset,
)

JOINTS = [f"joint{i}" for i in range(1, 8)]


def make_lerobot_dataset(
    root: Path,
    *,
    seed: int,
    episodes: int = 2,
    frames: int = 6,
    task: str = "put the blue block into the red bowl",
    fps: int = 10,
    robot_type: str = "xarm7",
    size: tuple[int, int] = (64, 48),
    action_space: str = "joint",
) -> Path:
    """Write the dataset at `root` (replaced) and return root. Episode e of seed s has
    observation.state[:, 0] == s * 100 + e (identity in the data)."""
    width, height = size
    rng = np.random.default_rng(seed)

    def episode(e: int) -> EpisodeRecord:
        arm = rng.normal(size=(frames, 7))
        ee = np.column_stack([rng.normal(size=(frames, 3)), np.tile([1, 0, 0, 0], (frames, 1))])
        state, action = state_and_action(
            arm, np.linspace(1, 0, frames), arm + 0.01, np.ones(frames), ee, action_space
        )
        state[:, 0] = seed * 100 + e
        shades = rng.integers(0, 255, size=frames)

        def images():
            for i in range(frames):
                img = np.full((height, width, 3), shades[i], np.uint8)
                yield img, img[::-1].copy()

        return EpisodeRecord(state, action, images(), task)

    write_dataset(
        Path(root),
        f"dream/test-{seed}",
        fps=fps,
        robot_type=robot_type,
        features=dataset_features(width, height, JOINTS, action_space),
        episodes=[episode(e) for e in range(episodes)],
    )
    return Path(root)
