"""services/training/datasets.py: datasets of different robots, fps, cameras or action spaces
are refused naming the difference; compatible ones merge with lerobot's aggregate_datasets with
every task kept and stats recomputed over all rows."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.training import (
    IncompatibleDatasets,
    check_compatible,
    merge_datasets,
    read_dataset_info,
)
from tests.factories.datasets import make_lerobot_dataset


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ds")
    a = make_lerobot_dataset(tmp / "a", seed=1, episodes=2, frames=5, task="stack the cubes")
    b = make_lerobot_dataset(tmp / "b", seed=2, episodes=1, frames=4, task="open the drawer")
    return tmp, a, b


def test_info_reads_robot_fps_cameras_and_spaces(two):
    _, a, _ = two
    info = read_dataset_info(a, "a")
    assert (info.robot_type, info.fps, info.episodes, info.frames) == ("xarm7", 10, 2, 10)
    assert info.cameras == {
        "observation.images.front": (48, 64, 3),
        "observation.images.wrist": (48, 64, 3),
    }
    assert info.action[1] == (8,) and info.action[0][-1] == "gripper"


def test_differences_are_named(two):
    _, a, _ = two
    base = read_dataset_info(a, "a")
    cases = {
        "robot 'xarm7' vs 'panda'": {"robot_type": "panda"},
        "fps 10 vs 30": {"fps": 30},
        "cameras": {"cameras": {"observation.images.front": (48, 64, 3)}},
        "camera observation.images.wrist shape [48, 64, 3] vs [96, 128, 3]": {
            "cameras": {**base.cameras, "observation.images.wrist": (96, 128, 3)}
        },
        "action space": {"action": (("x", "y"), (2,))},
        "features ['observation.environment_state']": {
            "others": {"observation.environment_state": (14,)}
        },
    }
    for expected, change in cases.items():
        other = type(base)(**{**base.__dict__, **change, "name": "b"})
        with pytest.raises(IncompatibleDatasets, match="datasets a and b") as err:
            check_compatible([base, other])
        assert expected in err.value.message
    check_compatible([base, base])


def test_an_ee_dataset_does_not_merge_with_a_joint_one(tmp_path, two):
    _, a, _ = two
    ee = make_lerobot_dataset(tmp_path / "ee", seed=3, episodes=1, frames=3, action_space="ee")
    with pytest.raises(IncompatibleDatasets, match="action space"):
        merge_datasets([a, ee], "dream/merged", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_merge_keeps_every_task_and_recomputes_stats(two):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    tmp, a, b = two
    info = merge_datasets([a, b], "dream/merged", tmp / "merged")
    assert (info.episodes, info.frames) == (3, 14)
    ds = LeRobotDataset("dream/merged", root=tmp / "merged")
    tasks = sorted(ds.meta.tasks.index)
    assert tasks == ["open the drawer", "stack the cubes"]
    assert [ds[i]["task"] for i in (0, 10)] == ["stack the cubes", "open the drawer"]
    rows = np.stack([ds[i]["observation.state"].numpy() for i in range(len(ds))])
    stats = json.loads((tmp / "merged" / "meta" / "stats.json").read_text())
    state = stats["observation.state"]
    np.testing.assert_allclose(state["mean"], rows.mean(axis=0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(state["min"], rows.min(axis=0), rtol=1e-6)
    np.testing.assert_allclose(state["max"], rows.max(axis=0), rtol=1e-6)
    assert state["count"] == [14]
