"""Planned top-down pick-and-place executed open loop in pybullet on examples/block_into_bowl
with the xArm7: the recorded frames pass the task rubric and carry operator labels, and a
grasp that closes on nothing aborts with "empty_grasp" naming the object."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from services.core.manifest import parse_manifest
from services.planner.sim.world import World
from services.planner.tamp.collision import CollisionChecker
from services.planner.tamp.execute import (
    OPERATORS,
    Execution,
    PlanFailure,
    Segment,
    execute_segments,
    plan_pick_and_place,
    top_down_wxyz,
)
from services.planner.tamp.timing import time_parameterize
from services.planner.taskspec import evaluate_rubric
from services.planner.taskspec.spec import build_task_spec
from services.scene.compose import compose_scene
from tests.factories.paths import EXAMPLES

EXAMPLE = EXAMPLES / "block_into_bowl"
GRASP_DZ = 0.005  # as the scripted rollout in test_taskspec_examples


@cache
def block_into_bowl():
    """(scene, task spec) of the shipped example, offline translator."""
    manifest = parse_manifest((EXAMPLE / "manifest.json").read_text())
    scene = compose_scene(manifest)
    return scene, build_task_spec(manifest.instruction, scene, translator="offline")


def plan_and_execute(*, grasp_dz: float = GRASP_DZ, move_block_m: float = 0.0) -> Execution:
    scene, _ = block_into_bowl()
    with World(scene) as world:
        assert world.robot.name == "xarm7"
        world.step(60)  # let the objects settle on the table
        with CollisionChecker(world) as checker:
            bowl, _ = world.object_pose("red_bowl")
            plan = plan_pick_and_place(
                world, checker, "blue_block", bowl, grasp_dz=grasp_dz, rng_seed=0
            )
        assert not isinstance(plan, PlanFailure), plan
        assert all(isinstance(s, Segment) for s in plan)
        if move_block_m:  # the block is pushed away after planning
            state = world.get_state()
            i = world.object_names.index("blue_block")
            state.object_poses[i, 1] += move_block_m
            world.set_state(state)
        return execute_segments(world, plan)


def test_planned_pick_and_place_passes_the_rubric():
    scene, spec = block_into_bowl()
    execution = plan_and_execute()
    assert execution.success, execution.reason
    assert execution.status == "succeeded"
    assert len(execution.operators) == len(execution.frames) > 0
    assert set(execution.operators) == set(OPERATORS)
    assert execution.joint_targets.shape[1] == 7
    assert any(f.finger_contacts == {"blue_block"} for f in execution.frames)
    result = evaluate_rubric(spec.rubric, execution.frames, scene)
    assert result.success, result
    # Frames labelled MoveHolding hold the block.
    labelled = zip(execution.frames, execution.operators, strict=True)
    holding = [f for f, op in labelled if op == "MoveHolding"]
    assert holding and all("blue_block" in f.finger_contacts for f in holding)


@pytest.mark.parametrize(
    "miss", [{"grasp_dz": 0.05}, {"move_block_m": 0.12}], ids=["too_high", "block_moved"]
)
def test_a_missed_grasp_is_an_empty_grasp_result(miss):
    execution = plan_and_execute(**miss)
    assert not execution.success
    assert execution.status == "empty_grasp"
    assert "blue_block" in execution.reason
    # It stops at the Pick: nothing is carried or placed.
    assert execution.operators[-1] == "Pick"
    assert "MoveHolding" not in execution.operators
    assert not any(f.finger_contacts for f in execution.frames)


def test_segment_rejects_unknown_operators():
    traj = time_parameterize(np.zeros((1, 7)), np.ones(7), np.ones(7), dt=1 / 240)
    with pytest.raises(ValueError, match="operator"):
        Segment("Fly", traj, 1.0)
    with pytest.raises(ValueError, match="open fraction"):
        Segment("MoveFree", traj, 1.5)


def test_fingers_closing_into_the_table_are_caught_before_execution():
    scene, _ = block_into_bowl()
    with World(scene) as world, CollisionChecker(world) as checker:
        block, _ = world.object_pose("blue_block")
        top = scene.support.top_z
        before = checker.gripper_positions

        def top_down_at(height: float) -> np.ndarray:
            ik = world.inverse_kinematics(
                [block[0] + 0.12, block[1], top + height], top_down_wxyz(0)
            )
            assert ik.success, height
            return ik.joint_positions

        # Lower the open hand until it would touch the table (the TCP is the closed
        # fingertips' centre; open, the tips sit well above it): linkage fingertips swing
        # down as they close, so just above that height they hit the table.
        heights = np.arange(0.03, -0.05, -0.0005)
        lowest = next(h for h in heights if checker.collision_reason(top_down_at(h - 0.0005)))
        why = checker.closing_reason(top_down_at(lowest), "blue_block")
        assert why is not None and "table" in why
        assert checker.closing_reason(top_down_at(0.03), "blue_block") is None
        assert checker.gripper_positions == before
