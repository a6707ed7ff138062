"""Collision checking for motion planning: a never-stepped pybullet DIRECT client holding the
robot (with self-collision), the support, the ground and the scene's objects, answering "is
this arm configuration valid?" (joint limits, self-collision, robot and held object versus
the environment). Robot base frame, meters, wxyz, radians."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
import numpy.typing as npt
import pybullet as p
from pybullet_utils.bullet_client import BulletClient
from scipy.spatial.transform import Rotation

from services.core.geometry import pose_matrix, wxyz_to_xyzw, xyzw_to_wxyz
from services.core.robot import RobotConfig
from services.core.scene import SceneDescription
from services.planner.sim.world import OwnsBulletClient, World, add_support, place_robot_base
from services.robots import get_robot
from services.scene.bodies import add_object

Array = npt.NDArray[np.float64]
# A name ignores every contact of that body; a pair ignores contacts between the two bodies.
Ignore = Iterable[str | tuple[str, str]]


class CollisionChecker(OwnsBulletClient):
    """Validity of arm configurations in a scene (or a World's current object poses).

    The gripper is rigid at `gripper_positions` (default open). Self-collision skips links
    joined rigidly or by one joint, pairs inside the gripper and the robot's
    extra["collision_exclude_pairs"]. A contact counts when its signed distance is below
    margin_m (0: touching is allowed, penetration is not).

    Attributes: bodies (name -> body id), joint_limits (n, 2) radians, calls (is_valid count).
    """

    def __init__(
        self,
        scene: SceneDescription | World,
        robot: RobotConfig | None = None,
        *,
        gripper_positions: Sequence[float] | None = None,
        margin_m: float = 0.0,
    ) -> None:
        world = scene if isinstance(scene, World) else None
        self.scene: SceneDescription = world.scene if world is not None else scene
        if robot is None:
            robot = world.robot if world is not None else get_robot(self.scene.robot.name)
        self.robot = robot
        self.margin_m = float(margin_m)
        self.calls = 0
        self._p = BulletClient(connection_mode=p.DIRECT)
        try:
            self._build(gripper_positions)
        except BaseException:
            self.close()
            raise
        if world is not None:
            for name in world.object_names:
                self.set_object_pose(name, *world.object_pose(name))

    # --- construction -------------------------------------------------------------------

    def _build(self, gripper_positions: Sequence[float] | None) -> None:
        c, scene, robot = self._p, self.scene, self.robot
        support = scene.support
        plane = c.createCollisionShape(p.GEOM_PLANE)
        ground_z = support.top_z - support.size_m[2]
        self.bodies: dict[str, int] = {
            "ground": c.createMultiBody(0, plane, -1, basePosition=[0, 0, ground_z]),
            support.name: add_support(c, support, visuals=False),
            "robot": self._load_robot(),
        }
        # Objects are dynamic (never stepped, so they stay put): Bullet skips static-static
        # pairs, and a held object must meet the static support.
        for i, obj in enumerate(scene.objects):
            self.bodies[obj.name] = add_object(c, obj, index=i, visuals=False)
        self._names = {body: name for name, body in self.bodies.items()}
        self.object_names = [o.name for o in scene.objects]
        rid = self._robot = self.bodies["robot"]

        joints, links, parents, fixed = {}, {}, {}, set()
        limits = {}
        for j in range(c.getNumJoints(rid)):
            info = c.getJointInfo(rid, j)
            joints[info[1].decode()] = j
            links[info[12].decode()] = j
            parents[j] = info[16]
            if info[2] == p.JOINT_FIXED:
                fixed.add(j)
            lo, hi = info[8], info[9]
            limits[j] = (lo, hi) if lo < hi else (-2 * math.pi, 2 * math.pi)
        self._link_names = {j: name for name, j in links.items()}
        self._link_names[-1] = robot.base_link
        self._arm = [joints[n] for n in robot.arm_joints]
        self._gripper = [joints[n] for n in robot.gripper_joints]
        self._ee = links[robot.ee_link]
        self.joint_limits = np.array([limits[j] for j in self._arm], dtype=np.float64)
        hand = {j for j in parents if _descends_from(j, self._ee, parents)} | {self._ee}
        self._hand = frozenset(hand)
        self._self_excluded = self._excluded_self_pairs(parents, fixed, links)
        for a, b in self._self_excluded:  # spare the narrow phase (also filtered per contact)
            c.setCollisionFilterPair(rid, rid, a, b, 0)

        positions = robot.gripper_open if gripper_positions is None else gripper_positions
        self.set_gripper(positions)
        self._set_arm(robot.home)
        tcp = pose_matrix(robot.tcp_xyz, robot.tcp_wxyz, rounding="scipy")
        self._ee_from_tcp = tcp
        self._held: str | None = None
        self._held_offset: tuple[list[float], list[float]] | None = None
        self._held_grasp: Array | None = None
        # Resting objects touch the support and each other: skip those pairs unless held.
        for name in self.object_names:
            self._set_env_collisions(name, enabled=False)

    def _load_robot(self) -> int:
        c = self._p
        flags = (
            p.URDF_USE_INERTIA_FROM_FILE
            | p.URDF_USE_SELF_COLLISION
            | p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
        )
        body = c.loadURDF(str(self.robot.urdf), useFixedBase=True, flags=flags)
        place_robot_base(c, body, self.scene.robot.base_pose)
        return body

    def _excluded_self_pairs(
        self, parents: dict[int, int], fixed: set[int], links: dict[str, int]
    ) -> frozenset[tuple[int, int]]:
        # Rigid groups: links joined by fixed joints move as one body.
        def group(j: int) -> int:
            while j in fixed:
                j = parents[j]
            return j

        all_links = [-1, *parents]
        excluded: set[tuple[int, int]] = set()
        for a in all_links:
            for b in all_links:
                if a >= b:
                    continue
                ga, gb = group(a), group(b)
                adjacent = ga == gb or parents.get(ga, -2) == gb or parents.get(gb, -2) == ga
                # The gripper is rigid during planning: its links' mutual contacts are moot.
                if adjacent or (a in self._hand and b in self._hand):
                    excluded.add((a, b))
        for name_a, name_b in self.robot.extra.get("collision_exclude_pairs", []):
            if name_a in links and name_b in links:
                a, b = sorted((links[name_a], links[name_b]))
                excluded.add((a, b))
        return frozenset(excluded)

    def _set_env_collisions(self, name: str, *, enabled: bool) -> None:
        body = self.bodies[name]
        others = [self.scene.support.name, "ground", *self.object_names]
        for other in others:
            if other != name:
                self._p.setCollisionFilterPair(body, self.bodies[other], -1, -1, int(enabled))

    # --- scene edits ----------------------------------------------------------------------

    def set_object_pose(
        self, name: str, position: Sequence[float], orientation_wxyz: Sequence[float]
    ) -> None:
        """Move object `name` to `position` (meters) / `orientation_wxyz`, robot base frame."""
        self._p.resetBasePositionAndOrientation(
            self.bodies[name], [float(v) for v in position], wxyz_to_xyzw(orientation_wxyz)
        )

    def object_pose(self, name: str) -> tuple[Array, Array]:
        """Position (3,) meters and orientation (4,) wxyz of object `name`."""
        pos, orn = self._p.getBasePositionAndOrientation(self.bodies[name])
        x, y, z, w = orn
        return np.asarray(pos, dtype=np.float64), np.array([w, x, y, z])

    def add_box(self, name: str, half_extents_m: Sequence[float], position: Sequence[float]) -> int:
        """A static box obstacle (not part of the scene) named `name`; returns its body id."""
        if name in self.bodies:
            raise ValueError(f"body {name!r} already exists")
        c = self._p
        shape = c.createCollisionShape(p.GEOM_BOX, halfExtents=[float(h) for h in half_extents_m])
        body = c.createMultiBody(0, shape, -1, basePosition=[float(v) for v in position])
        self.bodies[name] = body
        self._names[body] = name
        return body

    def set_gripper(self, positions: Sequence[float]) -> None:
        """Gripper joint positions (the robot's own convention) used for every check."""
        self.gripper_positions = tuple(float(v) for v in positions)
        for j, value in zip(self._gripper, positions, strict=True):
            self._p.resetJointState(self._robot, j, float(value))

    def closing_reason(
        self, q: Sequence[float], obj: str, fractions: Sequence[float] = (0.5, 0.25, 0.0)
    ) -> str | None:
        """None when the fingers can close at arm configuration q (radians): at each open
        `fraction` the hand touches nothing but `obj` (linkage fingertips swing toward the
        palm's axis and down as they close, into the support under a low grasp). The
        gripper positions in use before are restored."""
        before = self.gripper_positions
        try:
            for f in fractions:
                self.set_gripper(self.robot.gripper_positions(f))
                why = self.collision_reason(q, ignore=(("robot", obj),))
                if why:
                    return f"closing to {f:.2f}: {why}"
            return None
        finally:
            self.set_gripper(before)

    # --- queries --------------------------------------------------------------------------

    def tcp_pose(self, q: Sequence[float]) -> Array:
        """World-from-TCP (4, 4) at arm configuration q (radians)."""
        self._set_arm(q)
        return self._ee_matrix() @ self._ee_from_tcp

    def is_valid(
        self,
        q: Sequence[float],
        *,
        held_object: str | None = None,
        grasp_T: Array | None = None,
        ignore: Ignore = (),
        clearance_m: float = 0.0,
    ) -> bool:
        """True when arm configuration q (radians) is within the joint limits and free of
        self-collision and of robot (and `held_object`) contact with the environment.
        grasp_T: (4, 4) TCP-from-object transform of the held object (it moves rigidly with
        the TCP; its contacts with the hand are ignored). ignore: body names, or pairs of
        names, whose contacts do not count."""
        return (
            self.collision_reason(
                q, held_object=held_object, grasp_T=grasp_T, ignore=ignore, clearance_m=clearance_m
            )
            is None
        )

    def collision_reason(
        self,
        q: Sequence[float],
        *,
        held_object: str | None = None,
        grasp_T: Array | None = None,
        ignore: Ignore = (),
        clearance_m: float = 0.0,
    ) -> str | None:
        """None when q is valid (see is_valid), else why: "joint limit: <joint>" or the
        first colliding pair, "robot/<link> - <body>[/<link>]". clearance_m: how far the
        held object must stay from other objects (not the support), e.g. while carried."""
        self.calls += 1
        q = np.asarray(q, dtype=np.float64)
        limits = self.joint_limits
        outside = (q < limits[:, 0] - 1e-9) | (q > limits[:, 1] + 1e-9)
        if outside.any():
            return f"joint limit: {self.robot.arm_joints[int(np.argmax(outside))]}"
        self._hold(held_object, grasp_T)
        self._set_arm(q)
        c = self._p
        if held_object is not None:
            ee_pos, ee_orn = c.getLinkState(self._robot, self._ee, computeForwardKinematics=1)[4:6]
            pos, orn = c.multiplyTransforms(ee_pos, ee_orn, *self._held_offset)
            c.resetBasePositionAndOrientation(self.bodies[held_object], pos, orn)
        c.performCollisionDetection()
        names, pairs = _split_ignore(ignore)
        held_body = self.bodies[held_object] if held_object is not None else None
        for pt in c.getContactPoints(bodyA=self._robot):
            if pt[8] >= self.margin_m:
                continue
            link_a, body_b, link_b = pt[3], pt[2], pt[4]
            if body_b == self._robot:
                if (min(link_a, link_b), max(link_a, link_b)) in self._self_excluded:
                    continue
                return f"robot/{self._link_names[link_a]} - robot/{self._link_names[link_b]}"
            if body_b == held_body and link_a in self._hand:
                continue
            name_b = self._names[body_b]
            if name_b in names or "robot" in names or ("robot", name_b) in pairs:
                continue
            return f"robot/{self._link_names[link_a]} - {name_b}"
        if held_body is not None:
            for pt in c.getContactPoints(bodyA=held_body):
                if pt[8] >= self.margin_m or pt[2] == self._robot:
                    continue  # robot contacts were judged above
                name_b = self._names[pt[2]]
                if name_b in names or held_object in names or (held_object, name_b) in pairs:
                    continue
                return f"{held_object} - {name_b}"
            if clearance_m > 0:
                for name_b in self.object_names:
                    if name_b == held_object or name_b in names or (held_object, name_b) in pairs:
                        continue
                    near = c.getClosestPoints(held_body, self.bodies[name_b], clearance_m)
                    if near:
                        gap = min(pt[8] for pt in near)
                        return f"{held_object} - {name_b} ({gap * 100:.1f} cm apart)"
        return None

    # --- internals ------------------------------------------------------------------------

    def _set_arm(self, q: Sequence[float]) -> None:
        # One call for all joints: per-joint resets were a third of a check's cost.
        self._p.resetJointStatesMultiDof(self._robot, self._arm, [[float(v)] for v in q])

    def _ee_matrix(self) -> Array:
        state = self._p.getLinkState(self._robot, self._ee, computeForwardKinematics=1)
        return pose_matrix(state[4], xyzw_to_wxyz(state[5]), rounding="scipy")

    def _hold(self, held_object: str | None, grasp_T: Array | None) -> None:
        if held_object is not None and grasp_T is None:
            raise ValueError("held_object needs grasp_T (TCP-from-object, 4x4)")
        if held_object != self._held:
            if self._held is not None:
                self._set_env_collisions(self._held, enabled=False)
            if held_object is not None:
                self._set_env_collisions(held_object, enabled=True)
            self._held = held_object
            self._held_grasp = None
        if held_object is not None:
            grasp_T = np.asarray(grasp_T, dtype=np.float64)
            if self._held_grasp is not None and np.array_equal(grasp_T, self._held_grasp):
                return  # a planner checks thousands of states with one grasp
            self._held_grasp = grasp_T.copy()
            ee_from_object = self._ee_from_tcp @ grasp_T
            self._held_offset = (
                ee_from_object[:3, 3].tolist(),
                Rotation.from_matrix(ee_from_object[:3, :3]).as_quat().tolist(),
            )


def _split_ignore(ignore: Ignore) -> tuple[set[str], set[tuple[str, str]]]:
    names: set[str] = set()
    pairs: set[tuple[str, str]] = set()
    for item in ignore:
        if isinstance(item, str):
            names.add(item)
        else:
            a, b = item
            pairs.update({(a, b), (b, a)})
    return names, pairs


def _descends_from(link: int, ancestor: int, parents: dict[int, int]) -> bool:
    while link >= 0:
        link = parents[link]
        if link == ancestor:
            return True
    return False


__all__ = ["CollisionChecker"]
