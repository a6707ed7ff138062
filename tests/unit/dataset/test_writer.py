"""LeRobot writing and assembly (services/dataset): shard datasets written with lerobot's
writer load back with LeRobotDataset, keep state rows exactly, merge in shard order, and a
rewrite replaces instead of appending."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.dataset.assemble import merge_shard_datasets
from services.dataset.writer import (
    EpisodeRecord,
    dataset_features,
    state_and_action,
    write_dataset,
)

W, H = 64, 48
JOINTS = [f"joint{i}" for i in range(1, 8)]


def episode(tag: int, frames: int = 6) -> EpisodeRecord:
    rng = np.random.default_rng(tag)
    arm = rng.normal(size=(frames, 7))
    state, action = state_and_action(arm, np.linspace(1, 0, frames), arm + 0.01, np.ones(frames))
    state[:, 0] = tag  # episode identity in the data

    def images():
        for i in range(frames):
            img = np.full((H, W, 3), (tag * 40 + i * 5) % 255, np.uint8)
            yield img, img[::-1].copy()

    return EpisodeRecord(state, action, images(), "put the blue block into the red bowl")


def write(root: Path, tags: list[int]) -> tuple[int, int]:
    return write_dataset(
        root,
        "dream/test",
        fps=20,
        robot_type="xarm7",
        features=dataset_features(W, H, JOINTS),
        episodes=[episode(t) for t in tags],
    )


def test_state_and_action_rows():
    arm = np.arange(12, dtype=float).reshape(4, 3)
    state, action = state_and_action(arm, np.ones(4), arm * 10, np.zeros(4))
    np.testing.assert_array_equal(state[:, :3], arm)
    np.testing.assert_array_equal(action[:3, :3], arm[1:] * 10)  # the next frame's target
    np.testing.assert_array_equal(action[3, :3], arm[3] * 10)
    with pytest.raises(ValueError, match="ee_pose"):
        state_and_action(arm, np.ones(4), arm, np.zeros(4), action_space="ee")


def test_shards_merge_in_order_and_load_with_lerobot(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    assert write(tmp_path / "s0", [1, 2]) == (2, 12)
    assert write(tmp_path / "s1", [3]) == (1, 6)
    summary = merge_shard_datasets([tmp_path / "s0", tmp_path / "s1"], "dream/x", tmp_path / "all")
    assert (summary.episodes, summary.frames, summary.fps) == (3, 18, 20)
    ds = LeRobotDataset("dream/x", root=tmp_path / "all")
    assert ds.num_episodes == 3 and ds.num_frames == 18
    firsts = [float(ds[i * 6]["observation.state"][0]) for i in range(3)]
    assert firsts == [1.0, 2.0, 3.0]
    item = ds[7]
    expected = episode(2).state[1]
    np.testing.assert_allclose(item["observation.state"].numpy(), expected, rtol=1e-6)
    assert tuple(item["observation.images.front"].shape) == (3, H, W)
    assert item["task"] == "put the blue block into the red bowl"

    # One shard holding the same episodes gives the same episode order and data.
    write(tmp_path / "one", [1, 2, 3])
    single = LeRobotDataset("dream/test", root=tmp_path / "one")
    for i in range(18):
        np.testing.assert_array_equal(
            single[i]["observation.state"].numpy(), ds[i]["observation.state"].numpy()
        )


def test_a_rewrite_replaces_the_shard(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    write(tmp_path / "s", [1, 2])
    write(tmp_path / "s", [5])
    ds = LeRobotDataset("dream/test", root=tmp_path / "s")
    assert ds.num_episodes == 1 and float(ds[0]["observation.state"][0]) == 5.0


def test_lerobot_train_runs_offline_on_a_written_dataset(tmp_path):
    """ACT for two optimiser steps on CPU, no hub, no pretrained backbone."""
    import os
    import subprocess
    import sys

    write(tmp_path / "ds", [1, 2])
    train = Path(sys.executable).with_name("lerobot-train")
    env = os.environ | {"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled"}
    proc = subprocess.run(
        [
            str(train),
            "--dataset.repo_id=dream/test",
            f"--dataset.root={tmp_path / 'ds'}",
            "--policy.type=act",
            "--policy.device=cpu",
            "--policy.pretrained_backbone_weights=null",
            "--policy.push_to_hub=false",
            "--steps=2",
            "--batch_size=2",
            "--num_workers=0",
            "--save_checkpoint=false",
            "--wandb.enable=false",
            f"--output_dir={tmp_path / 'train'}",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    log = proc.stdout + proc.stderr
    assert "2/2" in log and "End of training" in log, log[-2000:]


def test_contact_sheet_shows_first_middle_last_of_both_cameras(tmp_path):
    from PIL import Image

    from services.dataset.contact_sheet import write_contact_sheet

    write(tmp_path / "ds", [1, 2])
    episodes, frames, path = write_contact_sheet(
        tmp_path / "ds", "dream/test", tmp_path / "sheet.png", episode=1
    )
    assert (episodes, frames) == (2, 12)
    sheet = np.asarray(Image.open(path))
    assert sheet.shape == (2 * H, 3 * W, 3)
    # Episode 1 (tag 2): frame i is filled with (80 + 5 i) % 255; first, middle (2), last (5).
    for col, i in enumerate((0, 2, 5)):
        tile = sheet[:H, col * W : (col + 1) * W].astype(int)
        assert abs(int(np.median(tile)) - (80 + 5 * i)) <= 6


def test_end_effector_actions_are_the_next_tcp_pose():
    arm = np.zeros((3, 7))
    ee = np.arange(21, dtype=float).reshape(3, 7)
    _, action = state_and_action(
        arm, np.ones(3), arm, np.array([1.0, 0.0, 0.0]), ee_pose=ee, action_space="ee"
    )
    np.testing.assert_array_equal(action[:2, :7], ee[1:])
    np.testing.assert_array_equal(action[:, 7], [0.0, 0.0, 0.0])
    names = dataset_features(W, H, JOINTS, action_space="ee")["action"]["names"]
    assert names == ["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"]


def test_stats_json_is_rewritten_with_sorted_keys_whatever_order_lerobot_wrote(tmp_path):
    from services.dataset.writer import canonical_stats_json

    texts = []
    for order in (("b", "a"), ("a", "b")):
        root = tmp_path / "".join(order)
        (root / "meta").mkdir(parents=True)
        stats = {k: {"max": [1.0], "min": [0.0]} for k in order}
        (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
        texts.append(canonical_stats_json(root).read_bytes())
    assert texts[0] == texts[1]
    same = {"max": [1.0], "min": [0.0]}
    assert json.loads(texts[0]) == {"a": same, "b": same}
