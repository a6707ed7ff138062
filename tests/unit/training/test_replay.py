"""The replay policy through the closed-loop evaluator (services/training/replay.py): every
episode of a small generated dataset replays to a rubric success along its recording; the same
episodes with their actions one frame ahead of the observations score clearly lower and the
gate says why; the assemble stage runs the gate and reports it in the dataset card."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.core.errors import StageError
from services.core.manifest import Generation
from services.dataset.assemble import AssembleInputs, run_assemble
from services.training.evaluate import Layout, evaluate_policy
from services.training.replay import (
    ReplayPolicy,
    read_recorded_episodes,
    replay_gate,
    sample_episodes,
)
from tests.factories.twin import (
    example,
    make_twin,
    shift_actions,
    source_demos,
    twin_dataset,
)

# Planning two demos, rendering them and replaying them closed loop: about two minutes on a
# quiet core, more on a shared one.
pytestmark = pytest.mark.timeout(1200)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    good = twin_dataset()
    shifted = shift_actions(good, tmp_path_factory.mktemp("twin") / "shifted", frames=1)
    return good, shifted


@pytest.fixture(scope="module")
def gates(datasets):
    good, shifted = datasets
    every = list(range(len(source_demos())))
    return (
        replay_gate(make_twin(good), good, episodes=every),
        replay_gate(make_twin(shifted), shifted, episodes=every),
    )


def test_recorded_episodes_carry_their_layout_and_rows(datasets):
    good, _ = datasets
    episodes = read_recorded_episodes(good)
    demos = source_demos()
    assert [e.index for e in episodes] == list(range(len(demos)))
    for ep, demo in zip(episodes, demos, strict=True):
        assert ep.metadata["trial"] == demo.episode and ep.metadata["seed"] == list(demo.seed)
        layout = ep.layout
        np.testing.assert_allclose(layout.objects["blue_block"], demo.initial_poses[0])
        np.testing.assert_allclose(layout.arm_q, demo.arm_q[0])
        assert ep.actions.shape == (len(demo), 8) and ep.states.shape == (len(demo), 8)
        np.testing.assert_allclose(
            ep.environment_states, demo.object_poses.reshape(len(demo), -1), atol=1e-6
        )


def test_the_replay_policy_reproduces_every_episode(gates):
    good, _ = gates
    assert good.value >= 0.98 and good.passed, good.message
    assert good.report.successes == len(source_demos())
    # Closed loop from the recorded layout, the arm follows its recording to the radian's
    # hundredth at every frame (float32 actions, the renderer and Bullet in between).
    assert max(good.drift_rad.values()) < good.state_tolerance_rad
    body = good.to_json()
    assert body["passed"] and body["wilson_interval"][1] == 1.0


def test_actions_one_frame_ahead_score_clearly_lower_and_the_gate_says_so(gates):
    good, shifted = gates
    assert shifted.value <= good.value - 0.5
    assert not shifted.passed
    assert "do not reproduce its observations" in shifted.message
    assert "off by a frame" in shifted.message
    assert min(shifted.drift_rad.values()) > max(good.drift_rad.values())


def test_the_evaluator_is_deterministic_and_writes_videos(datasets, tmp_path):
    good, _ = datasets
    twin = make_twin(good)
    ep = read_recorded_episodes(good, [0])[0]
    steps = 12  # a prefix: determinism and the report's machinery, not the task
    runs = [
        evaluate_policy(
            twin, ReplayPolicy(ep), [ep.layout], max_steps=steps, video_dir=tmp_path / str(k)
        )
        for k in range(2)
    ]
    a, b = (r.to_json() for r in runs)
    for body in (a, b):
        for key in ("machine_s", "cpu_s", "control_steps_per_s"):
            body.pop(key)
        for e in body["per_episode"]:
            e.pop("wall_s")
    assert a == b
    assert a["control_steps"] == steps and a["episodes"] == 1
    assert a["success_rate"] == 0.0 and a["failures_by_stage"]  # 12 steps cannot finish it
    video = tmp_path / "0" / "episode_000.mp4"
    assert video.stat().st_size > 0
    import av

    with av.open(str(video)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == steps + 1
    assert frames[0].shape == (24, 64, 3)  # front | wrist, 32x24 each


def test_a_layout_from_elsewhere_is_named_by_its_seed(datasets):
    good, _ = datasets
    ep = read_recorded_episodes(good, [0])[0]
    layout = Layout(ep.layout.objects, seed=(1, 2, 3))
    assert layout.to_json()["seed"] == [1, 2, 3] and layout.to_json()["arm_q"] is None


def test_sample_episodes_spreads_over_the_dataset():
    assert sample_episodes(3, 5) == [0, 1, 2]
    assert sample_episodes(100, 5) == [0, 25, 50, 74, 99]
    assert sample_episodes(10, 1) == [0]


def test_assemble_runs_the_gate_and_reports_it_in_the_card(datasets, gates, tmp_path):
    good, shifted = datasets
    manifest, scene, spec = example()
    video = tmp_path / "video.mp4"
    video.write_bytes(b"not a video, hashed only")

    def inputs(root, gate, out):
        return AssembleInputs(
            shard_roots=[root],
            repo_id="dream/twin",
            out_dir=tmp_path / out,
            job_id="job",
            instruction=manifest.instruction,
            video=video,
            scene=scene,
            goals=[str(g) for g in spec.goals],
            rubric=spec.rubric.to_json(),
            generation=Generation(),
            splats="mesh fallback",
            replay_check=lambda _root: gate,
        )

    good_gate, bad_gate = gates
    summary = run_assemble(inputs(good, good_gate, "ok"))
    card = (summary.root / "README.md").read_text()
    lineage = json.loads(card.split("```json\n")[1].split("```")[0])
    assert lineage["replay_gate"]["passed"] and lineage["replay_gate"]["value"] >= 0.98
    assert lineage["renderer"].startswith("Gaussian splats sampled from meshes")
    with pytest.raises(StageError, match=r"replay success 0\.\d\d < 0\.98"):
        run_assemble(inputs(shifted, bad_gate, "bad"))
    card = (tmp_path / "bad" / "README.md").read_text()
    assert '"passed": false' in card
