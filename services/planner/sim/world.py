"""The compact geometric world a scene description instantiates in pybullet (its own DIRECT
client, 240 Hz): a ground plane, the support box, the robot articulation and the scene's
objects as scaled convex collision pieces; arm and gripper control, state save/restore,
contacts, inverse kinematics and camera rendering. Robot base frame, meters, wxyz."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pybullet as p
from pybullet_utils.bullet_client import BulletClient
from scipy.spatial.transform import Rotation

from services.core.camera import gl_projection, gl_view, pose_to_matrix
from services.core.errors import InvalidInput
from services.core.geometry import pose_matrix, wxyz_to_xyzw, xyzw_to_wxyz
from services.core.manifest import Intrinsics, Pose
from services.core.robot import RobotConfig
from services.core.scene import SceneDescription, Support
from services.robots import get_robot
from services.scene.bodies import add_object

Array = npt.NDArray[np.float64]

# How gripper joints are coupled when the robot's extra["gripper_coupling"] does not say:
# "equal" ties every gripper joint to the first with a gear constraint (q_i = q_0). Without
# it the Panda's fingers drift apart under load and the xArm's four-bar linkage (which
# pybullet cannot close) folds, and grasps slide off-centre or tilt.
_DEFAULT_COUPLING = {"panda": "equal"}
_GEAR_CONSTRAINT = {"erp": 0.8, "maxForce": 1000.0}
_FINGER_FRICTION = {"lateralFriction": 1.5, "spinningFriction": 0.02, "frictionAnchor": True}
# Some rolling resistance: a peach on a dished plate otherwise rocks for ever.
RESERVED_BODY_NAMES = ("robot", "ground")
# Constraint-solver iterations per step (pybullet's default is 50); they are most of a
# step's cost.
SOLVER_ITERATIONS = 50
_NEAR, _FAR = 0.02, 20.0


@dataclass(frozen=True)
class WorldState:
    """Everything stepping depends on: all movable robot joints (positions rad or m,
    velocities), object poses (N, 7: xyz, wxyz) and velocities (N, 6: linear m/s, angular
    rad/s) in scene order, and the arm and gripper position-control targets."""

    joint_positions: Array
    joint_velocities: Array
    object_poses: Array
    object_velocities: Array
    arm_targets: Array
    gripper_targets: Array

    def to_dict(self) -> dict:
        return {k: np.asarray(v).tolist() for k, v in self.__dict__.items()}

    @staticmethod
    def from_dict(data: dict) -> WorldState:
        return WorldState(**{k: np.asarray(v, dtype=np.float64) for k, v in data.items()})


@dataclass(frozen=True)
class Contact:
    """One contact point between two named bodies (link names for the robot, "" otherwise);
    distance_m < 0 is penetration, normal_force_n in newtons."""

    body_a: str
    link_a: str
    body_b: str
    link_b: str
    position_on_a: tuple[float, float, float]
    normal_on_b: tuple[float, float, float]
    distance_m: float
    normal_force_n: float


@dataclass(frozen=True)
class IKResult:
    """An inverse-kinematics answer: success when the TCP is within the tolerances."""

    success: bool
    joint_positions: Array
    position_error_m: float
    rotation_error_rad: float


@dataclass(frozen=True)
class CameraImage:
    """A rendered view: rgb (H, W, 3) uint8, depth_m (H, W) metric z along the optical axis,
    segmentation (H, W): body id + (link index + 1) << 24 (pybullet's object-and-link
    encoding: `& 0xFFFFFF` is the body, `>> 24` minus 1 the link, -1 for the base; -1 on the
    background)."""

    rgb: npt.NDArray[np.uint8]
    depth_m: Array
    segmentation: npt.NDArray[np.int32]


def add_support(client: BulletClient, support: Support, *, visuals: bool) -> int:
    """The support as a static box whose top face is at support.top_z."""
    half = [s / 2 for s in support.size_m]
    col = client.createCollisionShape(p.GEOM_BOX, halfExtents=half)
    vis = (
        client.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.62, 0.48, 0.33, 1])
        if visuals
        else -1
    )
    body = client.createMultiBody(
        baseMass=0,
        baseCollisionShapeIndex=col,
        baseVisualShapeIndex=vis,
        basePosition=[*support.center_xy, support.top_z - support.size_m[2] / 2],
    )
    client.changeDynamics(body, -1, lateralFriction=support.friction)
    return body


def load_robot(client: BulletClient, robot: RobotConfig, base_pose: Pose) -> int:
    """The robot URDF with a fixed base whose link frame (not inertial frame) is `base_pose`."""
    body = client.loadURDF(str(robot.urdf), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE)
    place_robot_base(client, body, base_pose)
    return body


def place_robot_base(client: BulletClient, body: int, base_pose: Pose) -> None:
    """loadURDF places the base's inertial frame; move it so the link frame lands on the pose."""
    inertial_pos, inertial_orn = client.getDynamicsInfo(body, -1)[3:5]
    world_from_link = pose_to_matrix(base_pose)
    local = pose_matrix(inertial_pos, xyzw_to_wxyz(inertial_orn), rounding="scipy")
    world_from_inertial = world_from_link @ local
    client.resetBasePositionAndOrientation(
        body,
        world_from_inertial[:3, 3].tolist(),
        Rotation.from_matrix(world_from_inertial[:3, :3]).as_quat().tolist(),
    )


class OwnsBulletClient:
    """Lifetime of an object holding its own pybullet client in `self._p`: close() is
    idempotent and the object is a context manager."""

    _p: BulletClient

    def close(self) -> None:
        """Disconnect this object's client (idempotent)."""
        client = getattr(self, "_p", None)
        if client is not None and client._client >= 0:
            try:
                client.disconnect()
            finally:
                client._client = -1

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class World(OwnsBulletClient):
    """A pybullet world built from a scene. The arm starts at the robot's home with the
    gripper open and objects at their initial poses. Non-movable objects are static bodies.

    robot: a RobotConfig to use instead of get_robot(scene.robot.name). visuals: load visual
    meshes (needed for rendering only). gui: open pybullet's GUI instead of DIRECT (debugging).

    Attributes: bodies (name -> pybullet body id: "robot", "ground", the support's name and
    every object's), object_names (scene order), gripper_links (child links of the gripper
    joints), hand_links (every moving link beyond the flange: what touches a grasped object).
    """

    def __init__(
        self,
        scene: SceneDescription,
        *,
        robot: RobotConfig | None = None,
        gui: bool = False,
        visuals: bool = False,
        time_step_s: float = 1.0 / 240.0,
    ) -> None:
        if robot is None:
            robot = get_robot(scene.robot.name)
        self.scene = scene
        self.robot = robot
        self.time_step_s = time_step_s
        self._p = BulletClient(connection_mode=p.GUI if gui else p.DIRECT)
        try:
            self._build(visuals)
        except BaseException:
            self.close()
            raise

    @property
    def client_id(self) -> int:
        """The pybullet physicsClientId of this world (never the default client)."""
        return self._p._client

    # --- construction -------------------------------------------------------------------

    def _build(self, visuals: bool) -> None:
        c, scene, robot = self._p, self.scene, self.robot
        c.setTimeStep(self.time_step_s)
        c.setPhysicsEngineParameter(numSolverIterations=SOLVER_ITERATIONS)
        c.setGravity(0, 0, -9.81)
        support = scene.support
        clash = [o.name for o in scene.objects if o.name in (*RESERVED_BODY_NAMES, support.name)]
        if clash:
            errors = [
                {"path": f"objects[{i}].name", "message": f"{o.name!r} is reserved"}
                for i, o in enumerate(scene.objects)
                if o.name in clash
            ]
            raise InvalidInput(f"reserved object names: {', '.join(clash)}", errors=errors)
        ground_z = support.top_z - support.size_m[2]
        plane = c.createCollisionShape(p.GEOM_PLANE)
        self.bodies: dict[str, int] = {
            "ground": c.createMultiBody(0, plane, -1, basePosition=[0, 0, ground_z]),
            support.name: add_support(c, support, visuals=visuals),
            "robot": load_robot(c, robot, scene.robot.base_pose),
        }
        for i, obj in enumerate(scene.objects):
            self.bodies[obj.name] = add_object(c, obj, index=i, visuals=visuals)
        self._names = {body: name for name, body in self.bodies.items()}
        self.object_names = [o.name for o in scene.objects]
        self._robot_id = self.bodies["robot"]

        joints, links = {}, {}
        self._movable: list[int] = []
        self._limits: list[tuple[float, float]] = []
        self._max_force: dict[int, float] = {}
        self._max_velocity: dict[int, float] = {}
        for j in range(c.getNumJoints(self._robot_id)):
            info = c.getJointInfo(self._robot_id, j)
            joints[info[1].decode()] = j
            links[info[12].decode()] = j
            if info[2] != p.JOINT_FIXED:
                self._movable.append(j)
                lo, hi = info[8], info[9]
                self._limits.append((lo, hi) if lo < hi else (-2 * math.pi, 2 * math.pi))
                self._max_force[j] = info[10] if info[10] > 0 else 100.0
                self._max_velocity[j] = info[11]
        self._link_names = {j: name for name, j in links.items()}
        missing = [n for n in (*robot.arm_joints, *robot.gripper_joints) if n not in joints]
        if missing or robot.ee_link not in links:
            raise InvalidInput(
                f"robot {robot.name}: URDF lacks {', '.join(missing or [robot.ee_link])}",
                errors=[{"path": "robot.name", "message": "robot model does not match its URDF"}],
            )
        self._arm = [joints[n] for n in robot.arm_joints]
        self._gripper = [joints[n] for n in robot.gripper_joints]
        self._ee = links[robot.ee_link]
        self.gripper_links = tuple(self._link_names[j] for j in self._gripper)
        # Every moving link beyond the flange touches what is grasped: fingers, and for
        # linkage grippers the knuckles and pads driven through passive joints.
        parents = {j: c.getJointInfo(self._robot_id, j)[16] for j in range(len(joints))}
        hand = [j for j in self._movable if _descends_from(j, self._ee, parents)]
        self.hand_links = tuple(self._link_names[j] for j in hand)
        for j in hand:
            c.changeDynamics(self._robot_id, j, **_FINGER_FRICTION)
        coupling = robot.extra.get("gripper_coupling", _DEFAULT_COUPLING.get(robot.name))
        # Coupled: one motor on the first gripper joint, the others follow through stiff gear
        # constraints (motors on every joint fight the gears and fold the xArm's linkage).
        self._gripper_driven = self._gripper[:1] if coupling == "equal" else list(self._gripper)
        for follower in self._gripper[1:] if coupling == "equal" else []:
            c.setJointMotorControl2(self._robot_id, follower, p.VELOCITY_CONTROL, force=0)
            gear = c.createConstraint(
                self._robot_id,
                self._gripper[0],
                self._robot_id,
                follower,
                jointType=p.JOINT_GEAR,
                jointAxis=[1, 0, 0],
                parentFramePosition=[0, 0, 0],
                childFramePosition=[0, 0, 0],
            )
            c.changeConstraint(gear, gearRatio=-1.0, **_GEAR_CONSTRAINT)
        self._arm_targets = np.asarray(robot.home, dtype=np.float64)
        self._gripper_targets = np.asarray(robot.gripper_open, dtype=np.float64)
        self.set_arm(robot.home)
        for j, q in zip(self._gripper, robot.gripper_open, strict=True):
            c.resetJointState(self._robot_id, j, q)
        self.set_gripper(1.0)

    # --- stepping and control -------------------------------------------------------------

    def step(self, n: int = 1) -> None:
        """Advance n physics steps of time_step_s."""
        for _ in range(n):
            self._p.stepSimulation()

    def set_arm(self, q: Sequence[float]) -> None:
        """Teleport the arm to joint angles q (radians, zero velocity) and hold it there."""
        q = np.asarray(q, dtype=np.float64)
        for j, value in zip(self._arm, q, strict=True):
            self._p.resetJointState(self._robot_id, j, float(value), 0.0)
        self.command_arm(q)

    def get_arm(self) -> Array:
        """Arm joint angles (radians), shape (n_arm,)."""
        return np.array([s[0] for s in self._p.getJointStates(self._robot_id, self._arm)])

    def command_arm(self, q_target: Sequence[float], *, velocity_scale: float = 1.0) -> None:
        """Position control of the arm toward q_target (radians), each joint's speed capped at
        velocity_scale x the robot's joint velocity limit and its effort at the URDF's."""
        q_target = np.asarray(q_target, dtype=np.float64)
        self._arm_targets = q_target.copy()
        for j, target, vmax in zip(
            self._arm, q_target, self.robot.joint_velocity_limits, strict=True
        ):
            self._p.setJointMotorControl2(
                self._robot_id,
                j,
                p.POSITION_CONTROL,
                targetPosition=float(target),
                force=self._max_force[j],
                maxVelocity=vmax * velocity_scale,
            )

    def set_gripper(
        self,
        open_fraction: float | None = None,
        *,
        targets: Sequence[float] | None = None,
        force_n: float | None = None,
    ) -> None:
        """Position control of the gripper joints toward `open_fraction` (1 open, 0 closed,
        interpolated per joint between the robot's gripper_closed and gripper_open) or explicit
        joint `targets`, each joint's effort capped at force_n (default the robot's
        gripper_max_force). A coupled gripper drives its first joint only (with the summed
        effort, toward targets[0]); the rest follow through gear constraints."""
        if (open_fraction is None) == (targets is None):
            raise ValueError("give exactly one of open_fraction and targets")
        if targets is None:
            targets = np.asarray(self.robot.gripper_positions(open_fraction))
        self._gripper_targets = np.asarray(targets, dtype=np.float64).copy()
        force = self.robot.gripper_max_force if force_n is None else force_n
        # A coupled gripper's single motor carries the effort of all its joints.
        force *= len(self._gripper) / len(self._gripper_driven)
        for j in self._gripper_driven:
            target = self._gripper_targets[self._gripper.index(j)]
            kwargs = {"maxVelocity": self._max_velocity[j]} if self._max_velocity[j] > 0 else {}
            self._p.setJointMotorControl2(
                self._robot_id,
                j,
                p.POSITION_CONTROL,
                targetPosition=float(target),
                force=force,
                **kwargs,
            )

    def get_gripper(self) -> Array:
        """Gripper joint positions, shape (n_gripper,), in the robot's own convention."""
        return np.array([s[0] for s in self._p.getJointStates(self._robot_id, self._gripper)])

    # --- state ----------------------------------------------------------------------------

    def get_state(self) -> WorldState:
        c, robot = self._p, self._robot_id
        joints = c.getJointStates(robot, self._movable)
        poses, velocities = [], []
        for name in self.object_names:
            body = self.bodies[name]
            pos, orn = c.getBasePositionAndOrientation(body)
            lin, ang = c.getBaseVelocity(body)
            poses.append([*pos, *xyzw_to_wxyz(orn)])
            velocities.append([*lin, *ang])
        return WorldState(
            joint_positions=np.array([s[0] for s in joints]),
            joint_velocities=np.array([s[1] for s in joints]),
            object_poses=np.asarray(poses, dtype=np.float64).reshape(-1, 7),
            object_velocities=np.asarray(velocities, dtype=np.float64).reshape(-1, 6),
            arm_targets=self._arm_targets.copy(),
            gripper_targets=self._gripper_targets.copy(),
        )

    def set_state(self, state: WorldState) -> None:
        """Restore a get_state() snapshot (joints, objects, control targets)."""
        c, robot = self._p, self._robot_id
        for j, q, dq in zip(
            self._movable, state.joint_positions, state.joint_velocities, strict=True
        ):
            c.resetJointState(robot, j, float(q), float(dq))
        for name, pose, vel in zip(
            self.object_names, state.object_poses, state.object_velocities, strict=True
        ):
            body = self.bodies[name]
            c.resetBasePositionAndOrientation(body, pose[:3].tolist(), wxyz_to_xyzw(pose[3:]))
            c.resetBaseVelocity(body, vel[:3].tolist(), vel[3:].tolist())
        self.command_arm(state.arm_targets)
        self.set_gripper(targets=state.gripper_targets)

    # --- queries --------------------------------------------------------------------------

    def object_pose(self, name: str) -> tuple[Array, Array]:
        """Position (3,) meters and orientation (4,) wxyz of object `name`."""
        pos, orn = self._p.getBasePositionAndOrientation(self.bodies[name])
        return np.asarray(pos, dtype=np.float64), xyzw_to_wxyz(orn)

    def tcp_pose(self) -> tuple[Array, Array]:
        """Tool-centre-point position (3,) and orientation (4,) wxyz."""
        world_from_ee = self._link_matrix(self._ee)
        world_from_tcp = world_from_ee @ self._tcp_matrix()
        # scipy's sign, not w >= 0: the quaternion is recorded in the demos as it is.
        orientation = xyzw_to_wxyz(Rotation.from_matrix(world_from_tcp[:3, :3]).as_quat())
        return world_from_tcp[:3, 3].copy(), orientation

    def contacts(self, a: str, b: str | None = None) -> list[Contact]:
        """Current contact points of body `a` (with body `b`, or with anything), by name:
        "robot", "ground", the support's name, or an object name."""
        args = {"bodyA": self.bodies[a]}
        if b is not None:
            args["bodyB"] = self.bodies[b]
        return self._contacts(self._p.getContactPoints(**args))

    def near_points(self, a: str, b: str, distance_m: float) -> list[Contact]:
        """Closest points of bodies `a` and `b` within distance_m (computed now, not from the
        last step's contact manifold; normal_force_n is 0)."""
        return self._contacts(
            self._p.getClosestPoints(self.bodies[a], self.bodies[b], float(distance_m))
        )

    def _contacts(self, points) -> list[Contact]:
        out = []
        for pt in points:
            out.append(
                Contact(
                    body_a=self._names[pt[1]],
                    link_a=self._link_name(pt[1], pt[3]),
                    body_b=self._names[pt[2]],
                    link_b=self._link_name(pt[2], pt[4]),
                    position_on_a=tuple(pt[5]),
                    normal_on_b=tuple(pt[7]),
                    distance_m=pt[8],
                    normal_force_n=pt[9],
                )
            )
        return out

    def _link_name(self, body: int, link: int) -> str:
        if body != self._robot_id:
            return ""
        return self.robot.base_link if link < 0 else self._link_names[link]

    def _link_matrix(self, link: int) -> Array:
        state = self._p.getLinkState(self._robot_id, link, computeForwardKinematics=True)
        return pose_matrix(state[4], xyzw_to_wxyz(state[5]), rounding="scipy")

    def _tcp_matrix(self) -> Array:
        return pose_to_matrix(
            Pose(position=self.robot.tcp_xyz, orientation_wxyz=self.robot.tcp_wxyz)
        )

    # --- inverse kinematics -----------------------------------------------------------------

    def inverse_kinematics(
        self,
        position: Sequence[float],
        orientation_wxyz: Sequence[float],
        *,
        seed: Sequence[float] | None = None,
        position_tolerance_m: float = 0.002,
        rotation_tolerance_rad: float = 0.02,
        refinements: int = 4,
    ) -> IKResult:
        """Arm joints putting the TCP at `position` / `orientation_wxyz` (robot base frame):
        pybullet's damped least squares with null-space joint limits, seeded at `seed`
        (default the current arm) and refined from its own answer. The world's state is left
        as it was."""
        c, robot = self._p, self._robot_id
        saved = c.getJointStates(robot, self._movable)
        target = pose_to_matrix(
            Pose(position=tuple(position), orientation_wxyz=tuple(orientation_wxyz))
        )
        world_from_ee = target @ np.linalg.inv(self._tcp_matrix())
        ee_pos = world_from_ee[:3, 3].tolist()
        ee_orn = Rotation.from_matrix(world_from_ee[:3, :3]).as_quat().tolist()
        arm_dofs = [self._movable.index(j) for j in self._arm]
        q = np.asarray(seed if seed is not None else self.get_arm(), dtype=np.float64)
        lower = [lo for lo, _ in self._limits]
        upper = [hi for _, hi in self._limits]
        ranges = [hi - lo for lo, hi in self._limits]
        rest = [s[0] for s in saved]
        for dof, value in zip(arm_dofs, q, strict=True):
            rest[dof] = float(value)
        try:
            best = (math.inf, math.inf, q)
            for round_ in range(refinements):
                for j, value in zip(self._arm, q, strict=True):
                    c.resetJointState(robot, j, float(value))
                # Null-space limits pick the branch; later rounds polish without them (the
                # rest-pose pull otherwise leaves millimetres of error).
                null_space = (
                    {
                        "lowerLimits": lower,
                        "upperLimits": upper,
                        "jointRanges": ranges,
                        "restPoses": rest,
                    }
                    if round_ == 0
                    else {}
                )
                solution = c.calculateInverseKinematics(
                    robot,
                    self._ee,
                    ee_pos,
                    ee_orn,
                    maxNumIterations=100,
                    residualThreshold=1e-6,
                    **null_space,
                )
                q = np.clip(
                    np.asarray([solution[d] for d in arm_dofs]),
                    [lower[d] for d in arm_dofs],
                    [upper[d] for d in arm_dofs],
                )
                for j, value in zip(self._arm, q, strict=True):
                    c.resetJointState(robot, j, float(value))
                reached = self._link_matrix(self._ee)
                pos_err = float(np.linalg.norm(reached[:3, 3] - world_from_ee[:3, 3]))
                rot_err = float(
                    Rotation.from_matrix(reached[:3, :3].T @ world_from_ee[:3, :3]).magnitude()
                )
                if (pos_err, rot_err) < best[:2]:
                    best = (pos_err, rot_err, q.copy())
                if pos_err <= position_tolerance_m / 4 and rot_err <= rotation_tolerance_rad / 4:
                    break
        finally:
            for j, state in zip(self._movable, saved, strict=True):
                c.resetJointState(robot, j, state[0], state[1])
        pos_err, rot_err, q = best
        ok = pos_err <= position_tolerance_m and rot_err <= rotation_tolerance_rad
        return IKResult(ok, q, pos_err, rot_err)

    # --- rendering ---------------------------------------------------------------------------

    def render_camera(self, intrinsics: Intrinsics, camera_pose: Pose) -> CameraImage:
        """The view of a pinhole camera with exactly `intrinsics` whose pose (OpenCV axes) in
        the robot base frame is `camera_pose`, by TinyRenderer. Build the world with visuals."""
        world_from_camera = pose_to_matrix(camera_pose)
        w, h = intrinsics.width, intrinsics.height
        _, _, color, depth, seg = self._p.getCameraImage(
            w,
            h,
            viewMatrix=gl_view(world_from_camera),
            projectionMatrix=gl_projection(intrinsics, near=_NEAR, far=_FAR),
            lightDirection=[0.4, -0.3, 1.0],
            shadow=0,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
        )
        rgb = np.asarray(color, dtype=np.uint8).reshape(h, w, 4)[:, :, :3].copy()
        buffer = np.asarray(depth, dtype=np.float64).reshape(h, w)
        depth_m = _FAR * _NEAR / (_FAR - (_FAR - _NEAR) * buffer)
        return CameraImage(rgb, depth_m, np.asarray(seg, dtype=np.int32).reshape(h, w))


def _descends_from(link: int, ancestor: int, parents: dict[int, int]) -> bool:
    while link >= 0:
        link = parents[link]
        if link == ancestor:
            return True
    return False


__all__ = [
    "RESERVED_BODY_NAMES",
    "CameraImage",
    "Contact",
    "IKResult",
    "World",
    "WorldState",
    "add_support",
    "load_robot",
]
