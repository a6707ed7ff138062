"""Unit tests of the pybullet world (services/planner/sim/world.py): a scripted top-down grasp
lifts a 4 cm block with each built-in robot, state round-trips and replays exactly, worlds are
headless and independent, control respects limits, and bad scenes are refused with paths."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from services.core.errors import InvalidInput
from services.planner.sim.world import World
from services.robots import list_robots
from tests.factories.scene import make_manifest_dict, make_scene, with_object

# TCP z axis pointing down (180 degrees about x), wxyz.
TOP_DOWN = (0.0, 1.0, 0.0, 0.0)
BLOCK_XY = (0.45, 0.05)

XARM7_MISSING = "xarm7" not in list_robots()


def grasp_scene(robot: str):
    from services.robots import get_robot

    config = get_robot(robot)
    objects = with_object(0, initial_pose={"position": [*BLOCK_XY, 0.02]})
    robot_data = {"name": robot, "capture_joint_positions": list(config.home)}
    return make_scene(robot=robot_data, objects=objects)


def move_tcp(world: World, position, *, steps: int) -> None:
    result = world.inverse_kinematics(position, TOP_DOWN)
    assert result.success, result
    world.command_arm(result.joint_positions)
    world.step(steps)


@pytest.mark.parametrize(
    "robot",
    [
        "panda",
        pytest.param(
            "xarm7",
            marks=pytest.mark.xfail(XARM7_MISSING, reason="xarm7 not available yet", strict=False),
        ),
    ],
)
def test_scripted_top_down_grasp_lifts_the_block(robot):
    with World(grasp_scene(robot)) as world:
        world.step(60)
        start, _ = world.object_pose("blue_block")
        above = start + np.array([0.0, 0.0, 0.15])
        # Approach above, descend, hold still, close, lift 10 cm, hold.
        ik = world.inverse_kinematics(above, TOP_DOWN)
        assert ik.success and ik.position_error_m < 1e-3
        world.set_arm(ik.joint_positions)
        world.set_gripper(1.0)
        world.step(60)
        move_tcp(world, start + np.array([0.0, 0.0, 0.005]), steps=360)
        tcp, _ = world.tcp_pose()
        assert np.linalg.norm(tcp - (start + np.array([0.0, 0.0, 0.005]))) < 0.005
        world.set_gripper(0.0)
        world.step(240)
        move_tcp(world, start + np.array([0.0, 0.0, 0.105]), steps=480)
        world.step(240)
        lifted, _ = world.object_pose("blue_block")
        tcp, _ = world.tcp_pose()
        assert lifted[2] - start[2] > 0.08
        offset = lifted - tcp
        # It stays in the hand: held by the fingers, not moving relative to the TCP.
        world.step(240)
        later, _ = world.object_pose("blue_block")
        tcp_later, _ = world.tcp_pose()
        assert np.linalg.norm((later - tcp_later) - offset) < 0.005
        touching = {c.link_a for c in world.contacts("robot", "blue_block")}
        assert len(touching & set(world.hand_links)) >= 2, touching


def test_panda_fingers_stay_coupled_when_closing_on_an_off_centre_block():
    with World(grasp_scene("panda")) as world:
        start, _ = world.object_pose("blue_block")
        ik = world.inverse_kinematics(start + np.array([0.0, 0.008, 0.005]), TOP_DOWN)
        world.set_arm(ik.joint_positions)
        world.step(30)
        world.set_gripper(0.0)
        world.step(240)
        left, right = world.get_gripper()
        assert abs(left - right) < 1e-3
        assert 0.015 < left < 0.025  # stopped by the 4 cm block, not closed


def test_state_round_trips_and_replays_exactly():
    with World(grasp_scene("panda")) as world:
        world.step(30)
        world.command_arm(np.asarray(world.robot.home) + 0.3)
        world.set_gripper(0.3)
        world.step(20)
        saved = world.get_state()
        world.step(200)
        first = world.get_state()
        world.set_state(saved)
        restored = world.get_state()
        world.step(200)
        second = world.get_state()
    # Joints and targets come back bit for bit; object quaternions within pybullet's own
    # renormalisation (1e-19), which the replay carries to at most about 1e-13.
    for field in saved.__dict__:
        np.testing.assert_allclose(
            getattr(restored, field), getattr(saved, field), rtol=0, atol=1e-15
        )
        np.testing.assert_allclose(
            getattr(second, field), getattr(first, field), rtol=0, atol=1e-11
        )
    np.testing.assert_array_equal(restored.joint_positions, saved.joint_positions)
    np.testing.assert_array_equal(second.joint_positions, first.joint_positions)
    assert not np.array_equal(first.joint_positions, saved.joint_positions)
    assert (
        type(saved).from_dict(saved.to_dict()).object_poses.tolist() == saved.object_poses.tolist()
    )


def test_worlds_are_headless_and_independent():
    first, second = World(grasp_scene("panda")), World(grasp_scene("panda"))
    try:
        assert first.client_id != second.client_id
        info = p.getConnectionInfo(physicsClientId=first.client_id)
        assert info["isConnected"] and info["connectionMethod"] == p.DIRECT
        first.set_arm(np.asarray(first.robot.home) + 0.2)
        first.step(10)
        np.testing.assert_allclose(second.get_arm(), second.robot.home, atol=1e-6)
        first.close()
        second.step(5)  # unaffected by the other's disconnect
        assert not p.getConnectionInfo(physicsClientId=first.client_id)["isConnected"]
    finally:
        first.close()
        second.close()


def test_scene_bodies_are_placed_and_resting():
    with World(make_scene()) as world:
        world.step(120)
        block, _ = world.object_pose("blue_block")
        bowl, _ = world.object_pose("red_bowl")
        np.testing.assert_allclose(block, [0.5, 0.1, 0.02], atol=2e-3)
        np.testing.assert_allclose(bowl, [0.5, -0.15, 0.03], atol=1e-9)  # static
        assert world.contacts("blue_block", "table")
        assert not world.contacts("blue_block", "red_bowl")
        assert p.getDynamicsInfo(world.bodies["red_bowl"], -1, world.client_id)[0] == 0.0
        mass = p.getDynamicsInfo(world.bodies["blue_block"], -1, world.client_id)[0]
        assert mass == pytest.approx(world.scene.object("blue_block").mass_kg)


def test_command_arm_respects_velocity_limits():
    with World(grasp_scene("panda")) as world:
        limits = np.asarray(world.robot.joint_velocity_limits)
        world.command_arm(np.asarray(world.robot.home) + 1.0, velocity_scale=0.5)
        world.step(12)  # past the start-up transient (the wrist is briefly dragged along)
        peak = np.zeros(len(limits))
        for _ in range(48):
            world.step()
            peak = np.maximum(peak, np.abs(world.get_state().joint_velocities[:7]))
        assert np.all(peak <= 0.5 * limits * 1.02)
        assert np.all(peak > 0.45 * limits)  # and they do move at the cap


def test_world_refuses_unknown_assets_with_their_path():
    scene = make_scene(objects=with_object(1, asset="teapot"))
    with pytest.raises(InvalidInput) as exc:
        World(scene)
    assert exc.value.errors[0]["path"] == "objects[1].asset"


def test_world_refuses_reserved_object_names():
    objects = make_manifest_dict()["objects"]
    objects[0]["name"] = "robot"
    with pytest.raises(InvalidInput) as exc:
        World(make_scene(objects=objects))
    assert exc.value.errors[0]["path"] == "objects[0].name"


def test_robot_base_pose_moves_the_whole_arm_rigidly():
    from services.core.geometry import pose_matrix

    with World(grasp_scene("panda")) as world:
        home = pose_matrix(*world.tcp_pose())
    np.testing.assert_allclose(home[:3, 3], [0.307, 0.0, 0.487], atol=2e-3)  # Panda "ready"
    yaw = np.pi / 2
    base = {
        "position": [0.1, -0.05, 0.02],
        "orientation_wxyz": [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)],
    }
    scene = grasp_scene("panda")
    moved = make_scene(robot=make_manifest_dict()["robot"] | {"base_pose": base}).robot
    with World(scene.model_copy(update={"robot": moved})) as world:
        tcp = pose_matrix(*world.tcp_pose())
    expected = pose_matrix(base["position"], base["orientation_wxyz"]) @ home
    np.testing.assert_allclose(tcp, expected, atol=1e-6)
