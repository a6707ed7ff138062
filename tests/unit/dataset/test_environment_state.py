"""The objects' poses per frame (`observation.environment_state`, on by default) and DREAM's
episode metadata (trial, seed, initial layout) in a written dataset: they load with lerobot,
survive the merge of shards in shard order, and the card's `renderer` line says which splats
were used."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from services.core.dataset_format import ENVIRONMENT_STATE
from services.core.manifest import Generation
from services.dataset.assemble import (
    RENDERERS,
    AssembleInputs,
    DatasetSummary,
    merge_shard_datasets,
    run_assemble,
)
from services.dataset.render import RenderParams, episode_metadata
from services.dataset.writer import EpisodeRecord, dataset_features, state_and_action, write_dataset
from services.training.replay import read_episode_metadata, read_recorded_episodes

W, H = 32, 24
JOINTS = [f"joint{i}" for i in range(1, 8)]
OBJECTS = ("blue_block", "red_bowl")


@dataclass(frozen=True)
class Demo:
    """A recorded episode as the render stage sees one (the planner's SourceDemo fields)."""

    episode: int
    seed: list[int]
    initial_poses: np.ndarray
    arm_q: np.ndarray
    gripper_command: np.ndarray
    object_poses: np.ndarray
    object_names: tuple[str, ...] = OBJECTS


def demo(trial: int, frames: int = 5) -> Demo:
    rng = np.random.default_rng(trial)
    poses = rng.normal(size=(frames, len(OBJECTS), 7))
    return Demo(
        trial, [7, 0xA06, trial], poses[0], rng.normal(size=(frames, 7)), np.ones(frames), poses
    )


def record(d: Demo) -> EpisodeRecord:
    n = len(d.arm_q)
    state, action = state_and_action(d.arm_q, np.ones(n), d.arm_q, d.gripper_command)

    def images():
        for i in range(n):
            img = np.full((H, W, 3), 10 * i, np.uint8)
            yield img, img

    return EpisodeRecord(
        state,
        action,
        images(),
        "task",
        environment_state=d.object_poses.reshape(n, -1).astype(np.float32),
        metadata=episode_metadata(d),
    )


def write(root, trials):
    return write_dataset(
        root,
        "dream/env",
        fps=20,
        robot_type="xarm7",
        features=dataset_features(W, H, JOINTS, object_names=OBJECTS),
        episodes=[record(demo(t)) for t in trials],
    )


def test_environment_state_is_on_by_default_and_named_per_object_pose():
    assert Generation().environment_state is True
    assert Generation().replay_check_episodes == 5
    assert RenderParams.from_generation(Generation()).environment_state is True
    names = dataset_features(W, H, JOINTS, object_names=OBJECTS)[ENVIRONMENT_STATE]["names"]
    assert names[:8] == [
        "blue_block.x",
        "blue_block.y",
        "blue_block.z",
        "blue_block.qw",
        "blue_block.qx",
        "blue_block.qy",
        "blue_block.qz",
        "red_bowl.x",
    ]
    assert ENVIRONMENT_STATE not in dataset_features(W, H, JOINTS)


def test_poses_and_episode_metadata_survive_the_merge_in_shard_order(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    write(tmp_path / "s0", [3, 8])
    write(tmp_path / "s1", [12])
    merge_shard_datasets([tmp_path / "s0", tmp_path / "s1"], "dream/env", tmp_path / "all")
    meta = read_episode_metadata(tmp_path / "all")
    assert [meta[e]["trial"] for e in range(3)] == [3, 8, 12]
    assert meta[2]["seed"] == [7, 0xA06, 12]
    layout = meta[1]["initial_layout"]
    np.testing.assert_allclose(layout["objects"]["red_bowl"], demo(8).initial_poses[1])
    np.testing.assert_allclose(layout["arm_q"], demo(8).arm_q[0])
    assert layout["gripper_command"] == 1.0

    ds = LeRobotDataset("dream/env", root=tmp_path / "all")
    item = ds[5 + 2]  # episode 1 (trial 8), frame 2
    np.testing.assert_allclose(
        item[ENVIRONMENT_STATE].numpy(), demo(8).object_poses[2].reshape(-1), rtol=1e-6
    )
    rows = read_recorded_episodes(tmp_path / "all", [2])[0]
    np.testing.assert_allclose(
        rows.environment_states, demo(12).object_poses.reshape(5, -1), rtol=1e-6
    )


def test_metadata_is_all_or_nothing(tmp_path):
    a, b = record(demo(1)), record(demo(2))
    b = EpisodeRecord(b.state, b.action, b.images, b.task, b.environment_state, None)
    with pytest.raises(ValueError, match="every episode has it or none"):
        write_dataset(
            tmp_path / "x",
            "dream/env",
            fps=20,
            robot_type="xarm7",
            features=dataset_features(W, H, JOINTS, object_names=OBJECTS),
            episodes=[a, b],
        )


def test_the_card_names_the_splats_it_was_rendered_from(tmp_path):
    from tests.factories.twin import example

    write(tmp_path / "s0", [1])
    _, scene, spec = example()
    video = tmp_path / "v"
    video.write_bytes(b"v")
    for source in ("reconstruction", "mesh fallback"):
        summary: DatasetSummary = run_assemble(
            AssembleInputs(
                shard_roots=[tmp_path / "s0"],
                repo_id="dream/env",
                out_dir=tmp_path / source,
                job_id="j",
                instruction="task",
                video=video,
                scene=scene,
                goals=[],
                rubric=spec.rubric.to_json(),
                generation=Generation(),
                splats=source,
            )
        )
        card = (summary.root / "README.md").read_text()
        lineage = json.loads(card.split("```json\n")[1].split("```")[0])
        assert lineage["renderer"] == RENDERERS[source]
        assert "replay_gate" not in lineage  # no check asked for
    assert "reconstruction" in RENDERERS["reconstruction"]
    assert "mesh fallback" in RENDERERS["mesh fallback"]
