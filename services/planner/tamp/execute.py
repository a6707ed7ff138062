"""Open-loop execution of planned joint trajectories in a pybullet World (240 Hz position
control, gripper commands between segments, labelled SimFrames, empty-grasp detection), and a
simple top-down pick-and-place planner producing those segments. Radians, meters, wxyz."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from services.core.geometry import pose_matrix, yaw_of
from services.planner.sim.world import World
from services.planner.tamp.collision import CollisionChecker
from services.planner.tamp.motion import densify, plan_joint_path
from services.planner.tamp.timing import Trajectory, time_parameterize
from services.planner.taskspec.recording import (
    SimFrame,
    gripper_opening,
    pinched_objects,
    record_frame,
)

Array = npt.NDArray[np.float64]

OPERATORS = ("MoveFree", "Pick", "MoveHolding", "Place")
# Below this opening (0 closed .. 1 open) the fingers met nothing on the way in.
_FULLY_CLOSED = 0.02


@dataclass(frozen=True)
class Segment:
    """One operator's joint trajectory. gripper: open fraction (1 open, 0 closed) commanded
    during the segment. close_at_end: True closes the gripper after it (a grasp, checked for
    an empty hand), False opens it, None leaves it. obj: the object the segment acts on.
    step: the index of the skeleton step it executes (-1 when not from a skeleton)."""

    operator: str
    trajectory: Trajectory
    gripper: float
    close_at_end: bool | None = None
    obj: str | None = None
    step: int = -1

    def __post_init__(self) -> None:
        if self.operator not in OPERATORS:
            raise ValueError(f"operator must be one of {OPERATORS}, got {self.operator!r}")
        if not 0.0 <= self.gripper <= 1.0:
            raise ValueError("gripper is an open fraction in [0, 1]")


@dataclass(frozen=True)
class Execution:
    """The outcome of execute_segments. status: "succeeded" or "empty_grasp". frames: a
    SimFrame every record_every steps, operators: the operator label of each frame, steps:
    its skeleton step, frame_targets (frames, n) the arm target commanded at each frame and
    frame_gripper (frames,) the gripper command (open fraction). joint_targets: (steps, n)
    commanded arm joints (radians), one row per sim step."""

    success: bool
    status: str
    reason: str
    frames: list[SimFrame] = field(default_factory=list)
    operators: list[str] = field(default_factory=list)
    joint_targets: Array = field(default_factory=lambda: np.zeros((0, 0)))
    steps: list[int] = field(default_factory=list)
    frame_targets: Array = field(default_factory=lambda: np.zeros((0, 0)))
    frame_gripper: Array = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class PlanFailure:
    """Why plan_pick_and_place found no plan."""

    reason: str


def execute_segments(
    world: World,
    segments: Sequence[Segment],
    *,
    record_every: int = 10,
    settle_steps: int = 240,
    hold_steps: int = 24,
    release_steps: int | None = None,
) -> Execution:
    """Run `segments` open loop in `world`: at every sim step command the arm to the
    trajectory's q at that time (linear interpolation of its samples), then hold the last q
    for hold_steps; a gripper change after a segment runs settle_steps more (labelled with
    that segment). After a closing segment an empty hand aborts with status "empty_grasp".
    A final settle_steps follow the last segment. release_steps (default settle_steps)
    replaces settle_steps after an opening: fingers open faster than they close on an
    object. Frames start at t = 0."""
    release_steps = settle_steps if release_steps is None else release_steps
    if record_every < 1 or min(settle_steps, hold_steps, release_steps) < 0:
        raise ValueError("record_every must be >= 1, settle/hold/release steps >= 0")
    dt = world.time_step_s
    frames: list[SimFrame] = []
    operators: list[str] = []
    step_of: list[int] = []
    frame_targets: list[Array] = []
    frame_gripper: list[float] = []
    targets: list[Array] = []
    steps = 0
    gripper_cmd = 1.0
    label_step = -1

    def mark(label: str, q: Array, t: float) -> None:
        frames.append(record_frame(world, t))
        operators.append(label)
        step_of.append(label_step)
        frame_targets.append(np.asarray(q, dtype=np.float64))
        frame_gripper.append(gripper_cmd)

    def advance(q: Array, label: str) -> None:
        nonlocal steps
        world.command_arm(q)
        world.step(1)
        targets.append(np.asarray(q, dtype=np.float64))
        steps += 1
        if steps % record_every == 0:
            mark(label, q, steps * dt)

    def result(success: bool, status: str, reason: str = "") -> Execution:
        n = len(world.robot.arm_joints)
        joint_targets = np.array(targets) if targets else np.zeros((0, n))
        return Execution(
            success,
            status,
            reason,
            frames,
            operators,
            joint_targets,
            step_of,
            np.array(frame_targets) if frame_targets else np.zeros((0, n)),
            np.array(frame_gripper),
        )

    if segments:
        label_step = segments[0].step
        mark(segments[0].operator, world.get_arm(), 0.0)
    for seg in segments:
        traj = seg.trajectory
        label_step = seg.step
        gripper_cmd = seg.gripper
        world.set_gripper(seg.gripper)
        n_steps = int(np.ceil(traj.duration_s / dt))
        for k in range(1, n_steps + 1):
            t = min(k * dt, traj.duration_s)
            q = np.array([np.interp(t, traj.t, traj.q[:, j]) for j in range(traj.q.shape[1])])
            advance(q, seg.operator)
        last = traj.q[-1]
        for _ in range(hold_steps):
            advance(last, seg.operator)
        if seg.close_at_end is None:
            continue
        gripper_cmd = 0.0 if seg.close_at_end else 1.0
        world.set_gripper(gripper_cmd)
        for _ in range(settle_steps if seg.close_at_end else release_steps):
            advance(last, seg.operator)
        if seg.close_at_end:
            held = pinched_objects(world)
            opening = gripper_opening(world)
            expected = seg.obj or "an object"
            if (seg.obj is not None and seg.obj not in held) or not held or opening < _FULLY_CLOSED:
                what = f"pinched {sorted(held)}" if held else "nothing pinched"
                return result(
                    False,
                    "empty_grasp",
                    f"{seg.operator} closed on nothing: expected {expected} "
                    f"({what}, opening {opening:.2f})",
                )
    if segments:
        last_seg = segments[-1]
        for _ in range(settle_steps):
            advance(last_seg.trajectory.q[-1], last_seg.operator)
    return result(True, "succeeded")


def top_down_wxyz(yaw: float) -> Array:
    """wxyz of the TCP z axis pointing down (robot base frame), turned `yaw` rad about z."""
    x, y, z, w = (Rotation.from_euler("z", yaw) * Rotation.from_euler("x", np.pi)).as_quat()
    return np.array([w, x, y, z])


def plan_pick_and_place(
    world: World,
    checker: CollisionChecker,
    obj: str,
    target_pos: Sequence[float],
    *,
    grasp_dz: float,
    rng_seed: int,
    hover_m: float = 0.15,
    lower_m: float = 0.09,
    retreat_m: float = 0.05,
    velocity_fraction: float = 0.5,
    holding_velocity_fraction: float = 0.2,
    acceleration_rad_s2: float = 2.0,
    time_limit_s: float = 2.0,
) -> list[Segment] | PlanFailure:
    """A top-down pick of `obj` at its centre (grasp_dz m above it, fingers along its yaw)
    and place above `target_pos` (robot base frame, meters) from the world's current arm:
    MoveFree to hover_m above the grasp, Pick (descend, close; lift), MoveHolding to hover
    height above the target, Place (lower lower_m, open; retreat retreat_m up). Free-space
    moves are planned with plan_joint_path against `checker` (the held object attached while
    carrying); descend / lift / lower / retreat are joint-space straight lines. Velocities are
    velocity_fraction of the robot's limits (holding_velocity_fraction while carrying)."""
    robot = world.robot
    v_max = np.asarray(robot.joint_velocity_limits, dtype=np.float64)
    a_max = np.full_like(v_max, acceleration_rad_s2)
    pos, wxyz = world.object_pose(obj)
    orientation = top_down_wxyz(yaw_of(wxyz))
    grasp_at = pos + np.array([0.0, 0.0, grasp_dz])
    hover = grasp_at + np.array([0.0, 0.0, hover_m])
    carry = np.array([target_pos[0], target_pos[1], hover[2]])
    release = carry - np.array([0.0, 0.0, lower_m])
    retreat = release + np.array([0.0, 0.0, retreat_m])

    q_now = world.get_arm()
    poses = {"hover": hover, "grasp": grasp_at, "carry": carry, "release": release}
    poses["retreat"] = retreat
    q: dict[str, Array] = {}
    seed = q_now
    for name, position in poses.items():
        ik = world.inverse_kinematics(position, orientation, seed=seed)
        if not ik.success:
            return PlanFailure(
                f"no IK for {name} of {obj} at {np.round(position, 3).tolist()} "
                f"(error {ik.position_error_m:.4f} m)"
            )
        q[name] = seed = ik.joint_positions

    tcp_grasp = pose_matrix(grasp_at, orientation, rounding="scipy")
    grasp_T = np.linalg.inv(tcp_grasp) @ pose_matrix(pos, wxyz, rounding="scipy")

    def timed(path: Array, fraction: float) -> Trajectory:
        return time_parameterize(path, v_max * fraction, a_max, dt=world.time_step_s)

    def line(a: Array, b: Array) -> Array:
        return densify(np.stack([a, b]), 0.02)

    approach = plan_joint_path(
        checker, q_now, q["hover"], rng_seed=rng_seed, time_limit_s=time_limit_s
    )
    if not approach.success:
        return PlanFailure(f"MoveFree to above {obj}: {approach.status}: {approach.reason}")
    # The block sits under the lifted hand: the carry starts from its lifted pose.
    checker.set_object_pose(obj, *_held_pose(checker, q["hover"], grasp_T))
    transport = plan_joint_path(
        checker,
        q["hover"],
        q["carry"],
        rng_seed=rng_seed + 1,
        time_limit_s=time_limit_s,
        held_object=obj,
        grasp_T=grasp_T,
    )
    checker.set_object_pose(obj, pos, wxyz)
    if not transport.success:
        return PlanFailure(f"MoveHolding {obj}: {transport.status}: {transport.reason}")
    fast, slow = velocity_fraction, holding_velocity_fraction
    return [
        Segment("MoveFree", timed(approach.path, fast), 1.0, None, obj),
        Segment("Pick", timed(line(q["hover"], q["grasp"]), fast), 1.0, True, obj),
        Segment("Pick", timed(line(q["grasp"], q["hover"]), fast), 0.0, None, obj),
        Segment("MoveHolding", timed(transport.path, slow), 0.0, None, obj),
        Segment("Place", timed(line(q["carry"], q["release"]), fast), 0.0, False, obj),
        Segment("Place", timed(line(q["release"], q["retreat"]), fast), 1.0, None, obj),
    ]


def _held_pose(checker: CollisionChecker, q: Array, grasp_T: Array) -> tuple[Array, Array]:
    """Position / wxyz of an object held with TCP-from-object grasp_T at arm configuration q."""
    world_from_obj = checker.tcp_pose(q) @ grasp_T
    x, y, z, w = Rotation.from_matrix(world_from_obj[:3, :3]).as_quat()
    return world_from_obj[:3, 3].copy(), np.array([w, x, y, z])
