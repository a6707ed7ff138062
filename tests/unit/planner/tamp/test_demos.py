"""Source demonstrations end to end on the shipped examples (xArm7): generated demos pass
the rubric, carry per-frame operator labels, round-trip through npz, replay in a fresh
pybullet world to a rubric success, are deterministic per shard and seed, and an
infeasible task is a report with reasons (and the `tamp` stage fails with them)."""

from __future__ import annotations

import json
from functools import cache

import numpy as np
import pytest

from services.core.errors import StageError
from services.core.manifest import parse_manifest
from services.planner.sim.world import World
from services.planner.tamp.demos import (
    SourceDemo,
    TampParams,
    generate_source_demos,
    replay_demo,
)
from services.planner.tamp.execute import OPERATORS
from services.planner.tamp.particles import ParticleParams
from services.planner.tamp.shards import load_demos, run_tamp_shard, shard_quota
from services.planner.taskspec import evaluate_rubric
from services.planner.taskspec.spec import build_task_spec
from services.scene.compose import compose_scene
from tests.factories.paths import EXAMPLES

FAST = TampParams(particles=ParticleParams(particles=300))


@cache
def example(name: str):
    manifest = parse_manifest((EXAMPLES / name / "manifest.json").read_text())
    scene = compose_scene(manifest)
    return manifest, scene, build_task_spec(manifest.instruction, scene, translator="offline")


@cache
def two_demos():
    _, scene, spec = example("block_into_bowl")
    return generate_source_demos(scene, spec, demos=2, seed=11, params=FAST)


def test_demos_pass_and_are_labelled_by_operator():
    demos, report = two_demos()
    assert len(demos) == 2 and report.successes == 2
    assert report.attempts == report.successes + sum(report.failures.values())
    body = report.to_json()
    assert body["success_rate"] == 2 / report.attempts
    assert {"particles", "motion", "execution", "rubric"} <= set(body["phase_s"])
    assert body["segment_planning_s"]["count"] >= 6
    for demo in demos:
        n = len(demo)
        assert demo.arm_q.shape == (n, 7) and demo.arm_target.shape == (n, 7)
        assert demo.ee_pose.shape == (n, 7) and demo.object_poses.shape == (n, 2, 7)
        assert demo.fps == 20
        np.testing.assert_allclose(np.diff(demo.t), 1 / 20, atol=1e-9)
        names = [OPERATORS[i] for i in demo.operator]
        # The operators come in skeleton order, each a contiguous run of frames.
        runs = [op for i, op in enumerate(names) if i == 0 or names[i - 1] != op]
        assert runs == ["MoveFree", "Pick", "MoveHolding", "Place", "MoveFree"]
        steps = list(dict.fromkeys(demo.step.tolist()))
        assert steps == [0, 1, 2, 3, 4]  # 4: homing after the last skeleton step
        # The gripper is commanded closed while holding and open at the end.
        holding = demo.operator == OPERATORS.index("MoveHolding")
        assert np.all(demo.gripper_command[holding] == 0.0)
        assert demo.gripper_command[-1] == 1.0


def test_episodes_are_randomised_in_their_regions():
    demos, _ = two_demos()
    a, b = (d.initial_poses for d in demos)
    assert np.linalg.norm(a[0, :2] - b[0, :2]) > 1e-3
    _, scene, _ = example("block_into_bowl")
    for demo in demos:
        for i, name in enumerate(demo.object_names):
            region = scene.object(name).region
            x, y = demo.initial_poses[i, :2]
            assert region.x[0] - 0.01 <= x <= region.x[1] + 0.01
            assert region.y[0] - 0.01 <= y <= region.y[1] + 0.01


def test_a_saved_demo_replays_to_a_rubric_success(tmp_path):
    demos, _ = two_demos()
    _, scene, spec = example("block_into_bowl")
    path = tmp_path / "demo.npz"
    demos[0].save(path)
    loaded = SourceDemo.load(path)
    np.testing.assert_array_equal(loaded.arm_q, demos[0].arm_q)
    assert loaded.skeleton == demos[0].skeleton and loaded.seed == demos[0].seed
    with World(scene) as world:
        frames = replay_demo(world, loaded)
    assert len(frames) == len(loaded)
    verdict = evaluate_rubric(spec.rubric, frames, scene)
    assert verdict.success, verdict
    # The replay tracks the recording: the block ends where it ended.
    end = np.asarray(frames[-1].objects["blue_block"][0])
    assert np.linalg.norm(end - loaded.object_poses[-1, 0, :3]) < 0.02


def test_a_shard_is_deterministic_and_a_rerun_overwrites(tmp_path):
    _, scene, spec = example("block_into_bowl")
    first = run_tamp_shard(scene, spec, tmp_path / "a", demos=1, seed=5, shard=3, params=FAST)
    again = run_tamp_shard(scene, spec, tmp_path / "a", demos=1, seed=5, shard=3, params=FAST)
    assert [p.name for p in first.demos] == [p.name for p in again.demos]
    assert len(list((tmp_path / "a" / "demos").glob("*.npz"))) == 1
    other = run_tamp_shard(scene, spec, tmp_path / "b", demos=1, seed=5, shard=3, params=FAST)
    a, b = load_demos(tmp_path / "a")[0], load_demos(tmp_path / "b")[0]
    np.testing.assert_array_equal(a.arm_target, b.arm_target)
    np.testing.assert_array_equal(a.object_poses, b.object_poses)
    assert other.report["shard"] == 3
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert report["successes"] == 1


def test_shard_quotas_sum_to_the_total():
    assert [shard_quota(50, 5, k) for k in range(5)] == [10] * 5
    assert [shard_quota(7, 3, k) for k in range(3)] == [3, 2, 2]
    assert sum(shard_quota(1001, 17, k) for k in range(17)) == 1001
    with pytest.raises(ValueError):
        shard_quota(5, 2, 2)


def unreachable_bowl():
    manifest, _, _ = example("block_into_bowl")
    data = json.loads(manifest.model_dump_json())
    bowl = next(o for o in data["objects"] if o["name"] == "red_bowl")
    bowl["initial_pose"]["position"] = [0.5, -0.95, 0.0335]
    data["randomisation"] = None
    manifest = parse_manifest(data)
    scene = compose_scene(manifest)
    return scene, build_task_spec(manifest.instruction, scene, translator="offline")


def test_an_infeasible_task_is_a_report_with_reasons(tmp_path):
    scene, spec = unreachable_bowl()
    result = run_tamp_shard(
        scene,
        spec,
        tmp_path,
        demos=1,
        seed=0,
        shard=0,
        params=TampParams(particles=ParticleParams(particles=200), attempts_per_demo=2),
    )
    assert result.demos == ()
    report = result.report
    assert report["attempts"] == 2 and report["successes"] == 0
    assert report["failure_reasons"]
    assert report["message"].startswith("no feasible plan for goal In(blue_block, red_bowl): ")
    assert "reasons" in report["message"]


def test_the_tamp_stage_fails_with_the_planner_reasons(tmp_path, monkeypatch):
    from services.store.objects import LocalObjectStore
    from services.workers.registry import ShardContext
    from services.workers.stages import tamp as tamp_stage

    scene, spec = unreachable_bowl()
    manifest, _, _ = example("block_into_bowl")
    store = LocalObjectStore(tmp_path / "store")
    ctx = ShardContext(
        job_id="job1",
        tenant_id="t",
        stage="tamp",
        shard=0,
        shards=1,
        attempt=1,
        manifest=manifest.model_copy(
            update={"generation": manifest.generation.model_copy(update={"source_demos": 1})}
        ),
        upload_key="",
        store=store,
        workdir=tmp_path / "work",
    )
    prefix = ctx.input_prefix("taskspec")
    store.put_bytes(prefix + "scene.json", scene.model_dump_json().encode())
    store.put_bytes(prefix + "spec.json", json.dumps(spec.to_json()).encode())
    import services.planner.tamp.shards as shards_mod

    original = shards_mod.run_tamp_shard

    def cheap(*args, **kwargs):
        kwargs["params"] = TampParams(particles=ParticleParams(particles=200), attempts_per_demo=1)
        return original(*args, **kwargs)

    monkeypatch.setattr(shards_mod, "run_tamp_shard", cheap)
    with pytest.raises(StageError, match=r"no feasible plan for goal In\(blue_block, red_bowl\)"):
        tamp_stage.run_tamp(ctx)
