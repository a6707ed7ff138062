"""Simulator frames for success checking: SimFrame snapshots recorded from a pybullet World,
and the WorldView of a frame for the predicates and checkers. Robot base frame, meters, wxyz."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from services.core.scene import SceneDescription
from services.planner.taskspec.vocabulary import (
    WorldView,
    body,
    is_rounded,
    object_types,
    support_body,
)

if TYPE_CHECKING:
    from services.planner.sim.world import World

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

# Two hand contacts pinch an object when their normals are at least this far from parallel
# (cosine below -0.5: more than 120 degrees apart), i.e. the fingers press from opposite sides.
_PINCH_COSINE = -0.5
PINCH_DISTANCE_M = 0.001


@dataclass(frozen=True)
class SimFrame:
    """One recorded instant at time t (seconds from the rollout's start).

    objects: name -> (position m, orientation wxyz) of every scene object. tcp: the tool
    centre point's (position, wxyz). gripper_opening: 1 open .. 0 closed. finger_contacts:
    objects pinched between the fingers. joint_positions / joint_velocities: every movable
    robot joint (rad or m, URDF order, as WorldState). contacts: sorted pairs of body names
    ("robot", "ground", the support, objects) in contact. arm_positions: the arm joints
    (radians, the robot's arm_joints order). object_velocities: name -> (linear m/s,
    angular rad/s). attached: objects attached to the hand (none in the contact-grasping
    World)."""

    t: float
    objects: Mapping[str, tuple[Vec3, Quat]]
    tcp: tuple[Vec3, Quat]
    gripper_opening: float
    finger_contacts: frozenset[str]
    joint_positions: tuple[float, ...]
    joint_velocities: tuple[float, ...]
    contacts: frozenset[tuple[str, str]]
    arm_positions: tuple[float, ...] = ()
    object_velocities: Mapping[str, tuple[Vec3, Vec3]] = field(default_factory=dict)
    attached: frozenset[str] = frozenset()

    def touching(self, a: str, b: str) -> bool:
        """Whether bodies a and b are in contact."""
        return tuple(sorted((a, b))) in self.contacts


def _vec(values) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


def gripper_opening(world: World) -> float:
    """Mean fraction (0 closed .. 1 open) of the gripper joints between the robot's
    gripper_closed and gripper_open positions."""
    q = world.get_gripper()
    closed = np.asarray(world.robot.gripper_closed, dtype=np.float64)
    span = np.asarray(world.robot.gripper_open, dtype=np.float64) - closed
    moving = np.abs(span) > 1e-9
    if not moving.any():
        return 1.0
    return float(np.clip(np.mean((q[moving] - closed[moving]) / span[moving]), 0.0, 1.0))


def pinched_objects(world: World) -> frozenset[str]:
    """Objects touched by the hand's links from opposite sides (contact normals more than
    120 degrees apart): held between the fingers, not merely brushed. Touching is the last
    step's contact manifold or a closest point within PINCH_DISTANCE_M: a manifold point of
    a finger that slides along the object drops out for a step now and then while the
    object stays in the hand."""
    hand = set(world.hand_links)
    out = set()
    for name in world.object_names:
        for query in (
            lambda n=name: world.contacts("robot", n),
            lambda n=name: world.near_points("robot", n, PINCH_DISTANCE_M),
        ):  # the closest-point query only when the manifold shows no pinch
            normals = [np.asarray(c.normal_on_b) for c in query() if c.link_a in hand]
            if any(
                float(a @ b) < _PINCH_COSINE
                for i, a in enumerate(normals)
                for b in normals[i + 1 :]
            ):
                out.add(name)
                break
    return frozenset(out)


def body_contacts(world: World) -> frozenset[tuple[str, str]]:
    """Sorted pairs of distinct body names in contact now (robot self-contact excluded)."""
    pairs = set()
    for name in world.bodies:
        for c in world.contacts(name):
            if c.body_a != c.body_b:
                pairs.add(tuple(sorted((c.body_a, c.body_b))))
    return frozenset(pairs)


def record_frame(world: World, t: float = 0.0) -> SimFrame:
    """A SimFrame of `world` now, stamped t seconds (the caller's clock: steps x time_step_s)."""
    state = world.get_state()
    objects, velocities = {}, {}
    for i, name in enumerate(world.object_names):
        pose, vel = state.object_poses[i], state.object_velocities[i]
        objects[name] = (_vec(pose[:3]), _vec(pose[3:]))
        velocities[name] = (_vec(vel[:3]), _vec(vel[3:]))
    tcp_pos, tcp_wxyz = world.tcp_pose()
    return SimFrame(
        t=float(t),
        objects=objects,
        tcp=(_vec(tcp_pos), _vec(tcp_wxyz)),
        gripper_opening=gripper_opening(world),
        finger_contacts=pinched_objects(world),
        joint_positions=_vec(state.joint_positions),
        joint_velocities=_vec(state.joint_velocities),
        contacts=body_contacts(world),
        arm_positions=_vec(world.get_arm()),
        object_velocities=velocities,
    )


def view_of(frame: SimFrame, scene: SceneDescription) -> WorldView:
    """The WorldView of `frame`: its object poses with the scene's extents and support."""
    bodies = {scene.support.name: support_body(scene)}
    for obj in scene.objects:
        position, wxyz = frame.objects[obj.name]
        bodies[obj.name] = body(position, obj.size_m, wxyz, rounded=is_rounded(obj))
    return WorldView(
        bodies=bodies,
        support=scene.support.name,
        types=object_types(scene),
        tcp_position=np.asarray(frame.tcp[0], dtype=np.float64),
        gripper_opening=frame.gripper_opening,
        finger_contacts=frozenset(frame.finger_contacts),
        attached=frozenset(frame.attached),
    )


__all__ = [
    "SimFrame",
    "body_contacts",
    "gripper_opening",
    "pinched_objects",
    "record_frame",
    "view_of",
]
