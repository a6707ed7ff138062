"""Joint-space planning, collision checking and time parameterisation on the block-into-bowl
scene with both built-in arms: paths are collision-free when re-checked densely, failures
carry reasons, trajectories keep their limits and seeds reproduce paths."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.scene import SceneDescription
from services.planner.sim.world import World
from services.planner.tamp.collision import CollisionChecker
from services.planner.tamp.motion import densify, plan_joint_path
from services.planner.tamp.timing import time_parameterize
from services.robots import get_robot
from tests.factories.paths import EXAMPLES

SCENE = EXAMPLES / "block_into_bowl" / "scene.json"
ABOVE_BOWL = ([0.52, -0.16, 0.14], [0.0, 1.0, 0.0, 0.0])  # TCP pointing down, meters, wxyz


def make_problem(robot_name: str, *, wall: bool):
    scene = SceneDescription.model_validate_json(SCENE.read_text())
    robot = get_robot(robot_name)
    with World(scene, robot=robot) as world:
        ik = world.inverse_kinematics(*ABOVE_BOWL, seed=robot.home)
        checker = CollisionChecker(world)
    assert ik.success
    if wall:  # between the home pose and the bowl, too tall to pass straight
        checker.add_box("wall", [0.2, 0.01, 0.13], [0.5, -0.03, 0.13])
    return checker, np.array(robot.home), ik.joint_positions


@pytest.mark.parametrize("robot_name", ["xarm7", "panda"])
@pytest.mark.parametrize("wall", [False, True])
def test_planned_path_is_collision_free_when_rechecked_densely(robot_name, wall):
    checker, start, goal = make_problem(robot_name, wall=wall)
    result = plan_joint_path(checker, start, goal, rng_seed=3, time_limit_s=10.0)
    assert result.success, result.reason
    assert result.status == ("planned" if wall else "straight_line")
    np.testing.assert_allclose(result.path[0], start)
    np.testing.assert_allclose(result.path[-1], goal)
    dense = densify(result.path, 0.005)
    bad = [checker.collision_reason(q) for q in dense]
    assert [b for b in bad if b] == []
    checker.close()


def test_start_in_collision_returns_a_reason():
    checker, start, goal = make_problem("xarm7", wall=False)
    checker.add_box("block_at_home", [0.05, 0.05, 0.05], checker.tcp_pose(start)[:3, 3])
    result = plan_joint_path(checker, start, goal, rng_seed=0, time_limit_s=10.0)
    assert not result.success and result.status == "invalid_start" and result.path is None
    assert result.reason.startswith("start in collision: robot/")
    assert "block_at_home" in result.reason


def test_joint_limits_and_self_collision_are_invalid():
    checker, start, _ = make_problem("panda", wall=False)
    assert checker.is_valid(start)
    over = start.copy()
    over[3] = checker.joint_limits[3, 1] + 0.1
    assert checker.collision_reason(over).startswith("joint limit")
    folded = np.array([0.0, 0.0, 0.0, -3.0, 0.0, 0.5, 0.0])  # forearm into the upper arm
    reason = checker.collision_reason(folded)
    assert reason is not None and "robot/" in reason


def test_held_object_moves_with_the_tcp():
    checker, start, _ = make_problem("xarm7", wall=False)
    grasp_T = np.eye(4)
    grasp_T[2, 3] = 0.02  # block centre 2 cm beyond the TCP
    assert checker.is_valid(start, held_object="blue_block", grasp_T=grasp_T)
    pos, _ = checker.object_pose("blue_block")
    np.testing.assert_allclose(pos, (checker.tcp_pose(start) @ grasp_T)[:3, 3], atol=1e-6)
    # Lowered into the table, the held block collides even where the hand does not.
    low = start.copy()
    tcp_z = checker.tcp_pose(start)[2, 3]
    grasp_T[2, 3] = tcp_z + 0.01  # the block hangs below the table top
    reason = checker.collision_reason(low, held_object="blue_block", grasp_T=grasp_T)
    assert reason is not None and reason.startswith("blue_block - ")


def test_same_seed_gives_the_same_path():
    checker, start, goal = make_problem("panda", wall=True)
    # No time cap hit on simplification: seeded shortcutting is then reproducible.
    a = plan_joint_path(checker, start, goal, rng_seed=7, simplify_time_s=30.0, time_limit_s=10.0)
    b = plan_joint_path(checker, start, goal, rng_seed=7, simplify_time_s=30.0, time_limit_s=10.0)
    assert a.success and b.success
    np.testing.assert_array_equal(a.path, b.path)


@pytest.mark.parametrize("robot_name", ["xarm7", "panda"])
def test_time_parameterisation_respects_limits_and_reaches_goal(robot_name):
    checker, start, goal = make_problem(robot_name, wall=True)
    path = plan_joint_path(checker, start, goal, rng_seed=1, time_limit_s=10.0).path
    vmax = np.asarray(checker.robot.joint_velocity_limits)
    amax = np.full(len(vmax), 4.0)
    traj = time_parameterize(path, vmax, amax, dt=0.01)
    assert np.all(np.abs(traj.qd) <= vmax * 1.001)
    assert np.all(np.abs(traj.qdd) <= amax * 1.001)
    np.testing.assert_allclose(traj.q[-1], goal, atol=1e-9)
    np.testing.assert_allclose(traj.q[0], start, atol=1e-6)
    assert np.all(np.diff(traj.t) > 0)


def test_trapezoidal_fallback_follows_the_polyline():
    from services.planner.tamp.timing import _trapezoidal

    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    v, a = np.array([1.0, 0.5]), np.array([2.0, 1.0])
    traj = _trapezoidal(path, v, a, 0.01)
    assert np.all(np.abs(traj.qd) <= v * 1.001) and np.all(np.abs(traj.qdd) <= a * 1.001)
    # On the polyline: one joint is always at a corner value.
    on_first = np.isclose(traj.q[:, 1], 0.0) | np.isclose(traj.q[:, 0], 1.0)
    assert on_first.all()
    np.testing.assert_allclose(traj.q[-1], path[-1])
