"""The shipped example tasks (examples/block_into_bowl, examples/fruit_packing) end to end on
the task-spec side: their manifests compose to scenes, the offline translator gives the
expected goals, and the default rubric passes a scripted xArm7 pick-and-place in pybullet and
fails, at the transport stage of the object dropped, when the gripper opens mid-transport."""

from __future__ import annotations

from functools import cache

import numpy as np
from scipy.spatial.transform import Rotation

from services.core.manifest import parse_manifest
from services.planner.sim.world import World
from services.planner.taskspec import Atom, SimFrame, evaluate_rubric, record_frame
from services.planner.taskspec.spec import build_task_spec
from services.scene.compose import compose_scene
from tests.factories.paths import EXAMPLES

HOVER_M = 0.15  # approach / lift height above the grasp point


@cache
def example(name: str):
    """(manifest, scene, task spec) of the shipped example `name`, offline translator."""
    manifest = parse_manifest((EXAMPLES / name / "manifest.json").read_text())
    scene = compose_scene(manifest)
    spec = build_task_spec(manifest.instruction, scene, translator="offline")
    return manifest, scene, spec


def top_down(yaw: float) -> tuple[float, ...]:
    """wxyz of the TCP z axis pointing down, turned `yaw` about the world z axis."""
    x, y, z, w = (Rotation.from_euler("z", yaw) * Rotation.from_euler("x", np.pi)).as_quat()
    return (w, x, y, z)


def yaw_of(wxyz) -> float:
    w, x, y, z = wxyz
    return float(Rotation.from_quat([x, y, z, w]).as_euler("zyx")[0])


class Script:
    """A scripted rollout in World(scene) recording a frame every 10 steps."""

    def __init__(self, world: World):
        self.world = world
        self.steps = 0
        self.frames: list[SimFrame] = [record_frame(world, 0.0)]

    def run(self, n: int) -> None:
        for _ in range(n // 10):
            self.world.step(10)
            self.steps += 10
            self.frames.append(record_frame(self.world, self.steps * self.world.time_step_s))

    def move(self, position, yaw: float, n: int, speed: float = 1.0) -> None:
        """Command the arm to the top-down TCP pose at `position` / `yaw` and run n steps."""
        ik = self.world.inverse_kinematics(position, top_down(yaw))
        assert ik.success, ik
        self.world.command_arm(ik.joint_positions, velocity_scale=speed)
        self.run(n)

    def pick_and_place(
        self,
        obj: str,
        target: str,
        *,
        yaw_offset: float = 0.0,
        grasp_dz: float = 0.0,
        place_xy=(0.0, 0.0),
        lower_m: float = 0.09,
        drop: bool = False,
    ) -> None:
        """Top-down grasp of `obj` at its centre (fingers turned yaw_offset from its yaw, and
        grasp_dz above it), lift, carry above `target` (plus place_xy), lower lower_m, open,
        retreat; or open a short way along (drop)."""
        world = self.world
        pos, wxyz = world.object_pose(obj)
        goal, _ = world.object_pose(target)
        yaw = yaw_of(wxyz) + yaw_offset
        grasp_at = pos + np.array([0.0, 0.0, grasp_dz])
        hover = grasp_at + np.array([0.0, 0.0, HOVER_M])
        world.set_gripper(1.0)
        self.move(hover, yaw, 300)
        self.move(grasp_at, yaw, 360)
        world.set_gripper(0.0)
        self.run(240)
        self.move(hover, yaw, 480)
        carry = np.array([goal[0] + place_xy[0], goal[1] + place_xy[1], hover[2]])
        if drop:
            self.move(carry, yaw, 60, speed=0.2)  # part of the way: well short of the target
            world.set_gripper(1.0)
            self.run(240)
        self.move(carry, yaw, 480, speed=0.2)
        self.move(carry - np.array([0.0, 0.0, lower_m]), yaw, 360)
        world.set_gripper(1.0)
        self.run(240)
        self.move(carry + np.array([0.0, 0.0, 0.05]), yaw, 300)


def rollout(name: str, picks) -> tuple[list[SimFrame], object]:
    _, scene, _ = example(name)
    with World(scene) as world:
        script = Script(world)
        script.run(60)
        for pick in picks:
            script.pick_and_place(**pick)
        script.run(120)
    return script.frames, scene


# --- goals ---------------------------------------------------------------------------------


def test_the_examples_use_the_xarm7():
    for name in ("block_into_bowl", "fruit_packing"):
        _, scene, _ = example(name)
        assert scene.robot.name == "xarm7"


def test_block_into_bowl_goal():
    _, _, spec = example("block_into_bowl")
    assert spec.goals == (Atom("In", ("blue_block", "red_bowl")),)
    assert spec.translator == "offline"
    assert [s.name for s in spec.rubric.stages] == [
        "reach", "grasp", "lift", "transport", "place", "release", "settle",
    ]  # fmt: skip


def test_fruit_packing_goals():
    _, _, spec = example("fruit_packing")
    assert spec.goals == (
        Atom("On", ("banana", "red_plate")),
        Atom("On", ("peach", "red_plate")),
    )
    stages = ["reach", "grasp", "lift", "transport", "place", "release"]
    assert [s.name for s in spec.rubric.stages] == [
        *(f"{s}:banana" for s in stages),
        *(f"{s}:peach" for s in stages),
        "settle:banana",
        "settle:peach",
    ]


# --- scripted rollouts ---------------------------------------------------------------------

BLOCK = {"obj": "blue_block", "target": "red_bowl", "yaw_offset": 0.0, "grasp_dz": 0.005}


def test_block_into_bowl_rollout_passes():
    frames, scene = rollout("block_into_bowl", [BLOCK])
    result = evaluate_rubric(example("block_into_bowl")[2].rubric, frames, scene)
    assert result.success, result
    assert result.stages_passed == 7


def test_block_into_bowl_drop_fails_at_transport():
    frames, scene = rollout("block_into_bowl", [BLOCK | {"drop": True}])
    result = evaluate_rubric(example("block_into_bowl")[2].rubric, frames, scene)
    assert not result.success
    assert result.failed_stage == "transport", result
    assert result.stages_passed == 3
    assert "not grasped(blue_block)" in result.reason


# The banana is grasped across its short axis at its centre and laid beside the plate's centre
# (along its short axis, away from where the peach goes); the peach goes on the other side, clear
# of the banana's bounding box. Both are released about 1 cm above the plate.
PLATE_YAW = -0.5  # about the banana's yaw (-28.6 degrees): its short axis is (sin 0.5, cos 0.5)
SHORT_AXIS = np.array([-np.sin(PLATE_YAW), np.cos(PLATE_YAW)])
BANANA = {
    "obj": "banana",
    "target": "red_plate",
    "grasp_dz": -0.002,
    "place_xy": tuple(-0.04 * SHORT_AXIS),
    "lower_m": 0.125,
}
PEACH = {
    "obj": "peach",
    "target": "red_plate",
    "grasp_dz": 0.0045,
    "place_xy": tuple(0.05 * SHORT_AXIS),
    "lower_m": 0.125,
}


def test_fruit_packing_rollout_passes():
    frames, scene = rollout("fruit_packing", [BANANA, PEACH])
    assert any(f.finger_contacts == {"banana"} for f in frames)
    assert any(f.finger_contacts == {"peach"} for f in frames)
    result = evaluate_rubric(example("fruit_packing")[2].rubric, frames, scene)
    assert result.success, result
    assert result.stages_passed == 14


def test_fruit_packing_dropping_the_peach_fails_at_its_transport():
    frames, scene = rollout("fruit_packing", [BANANA, PEACH | {"drop": True}])
    result = evaluate_rubric(example("fruit_packing")[2].rubric, frames, scene)
    assert not result.success
    assert result.failed_stage == "transport:peach", result
    assert result.stages_passed == 9
    assert "not grasped(peach)" in result.reason
