"""The registry of robot models by name. Built-ins are created on first use; user robots are
registered from a URDF after checking that pybullet loads it and names what the config names."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from services.core.errors import InvalidInput
from services.core.robot import RobotConfig
from services.robots.builtin import BUILTIN_ROBOTS

_BUILTINS: dict[str, Callable[[], RobotConfig]] = BUILTIN_ROBOTS
_ROBOTS: dict[str, RobotConfig] = {}


def register_robot(config: RobotConfig) -> RobotConfig:
    _ROBOTS[config.name] = config
    return config


def list_robots() -> list[str]:
    return sorted(set(_BUILTINS) | set(_ROBOTS))


def get_robot(name: str) -> RobotConfig:
    """The robot called `name`; raises InvalidInput naming the known robots otherwise."""
    if name in _ROBOTS:
        return _ROBOTS[name]
    if name in _BUILTINS:
        return register_robot(_BUILTINS[name]())
    raise InvalidInput(
        f"unknown robot {name!r}; known: {', '.join(list_robots())}",
        errors=[{"path": "robot.name", "message": f"unknown robot {name!r}"}],
    )


def register_robot_from_urdf(
    name: str,
    urdf_path: str | Path,
    *,
    arm_joints: Sequence[str],
    gripper_joints: Sequence[str],
    gripper_open: Sequence[float],
    gripper_closed: Sequence[float],
    ee_link: str,
    home: Sequence[float],
    joint_velocity_limits: Sequence[float],
    base_link: str | None = None,
    tcp_xyz: Sequence[float] = (0.0, 0.0, 0.0),
    tcp_wxyz: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    wrist_camera_link: str = "",
    gripper_max_force: float = 40.0,
    reach_m: float = 0.8,
    extra: dict | None = None,
) -> RobotConfig:
    """Register a user robot (radians/meters, rad/s; tcp in the ee_link frame, wxyz).

    The URDF must load in pybullet (DIRECT); every named joint and link must exist, arm joints
    must be movable and lie in kinematic order between base_link (default: the URDF root) and
    ee_link, and home / gripper targets must be within the joint limits. Problems raise
    InvalidInput with one {path, message} per problem (path like "robot.arm_joints").
    Re-registering a user robot's name replaces it; built-in names are refused.
    """
    problems: list[tuple[str, str]] = []
    if name in _BUILTINS:
        problems.append(("robot.name", f"{name!r} is a built-in robot"))
    urdf = Path(urdf_path).expanduser().resolve()
    info = _urdf_info(urdf, problems)
    if info is not None:
        base_link = base_link or info.root
        _check_names(
            info, problems, arm_joints, gripper_joints, ee_link, base_link, wrist_camera_link
        )
        _check_values(info, problems, "robot.home", arm_joints, home)
        _check_values(info, problems, "robot.gripper_open", gripper_joints, gripper_open)
        _check_values(info, problems, "robot.gripper_closed", gripper_joints, gripper_closed)
    if len(joint_velocity_limits) != len(arm_joints):
        problems.append(
            (
                "robot.joint_velocity_limits",
                f"{len(arm_joints)} arm joints need {len(arm_joints)} values, "
                f"got {len(joint_velocity_limits)}",
            )
        )
    elif any(v <= 0 for v in joint_velocity_limits):
        problems.append(("robot.joint_velocity_limits", "velocity limits must be positive"))
    if len(tcp_xyz) != 3 or len(tcp_wxyz) != 4:
        problems.append(("robot.tcp", "tcp_xyz needs 3 values and tcp_wxyz 4"))
    _raise_if(problems)
    try:
        config = RobotConfig(
            name=name,
            urdf=urdf,
            base_link=base_link,
            arm_joints=tuple(arm_joints),
            gripper_joints=tuple(gripper_joints),
            gripper_open=tuple(float(v) for v in gripper_open),
            gripper_closed=tuple(float(v) for v in gripper_closed),
            ee_link=ee_link,
            home=tuple(float(v) for v in home),
            joint_velocity_limits=tuple(float(v) for v in joint_velocity_limits),
            tcp_xyz=tuple(float(v) for v in tcp_xyz),
            tcp_wxyz=tuple(float(v) for v in tcp_wxyz),
            wrist_camera_link=wrist_camera_link,
            gripper_max_force=gripper_max_force,
            reach_m=reach_m,
            extra=dict(extra or {}),
        )
    except ValueError as e:
        _raise_if([("robot", str(e))])
    return register_robot(config)


class _UrdfInfo:
    """What pybullet reports about a URDF: joints (type, limits, parent joint) and links."""

    def __init__(self, root: str, joints: list[tuple]) -> None:
        self.root = root
        # joint name -> (index, type, lower, upper, child link, parent joint index)
        self.joints = {
            j[1].decode(): (j[0], j[2], j[8], j[9], j[12].decode(), j[16]) for j in joints
        }
        self.links = [root, *(j[12].decode() for j in joints)]
        self.by_index = {j[0]: j[1].decode() for j in joints}

    def path_to(self, link: str) -> list[str]:
        """Joint names from the root to `link` (link = child of the last one)."""
        if link == self.root:
            return []
        index = next(v[0] for v in self.joints.values() if v[4] == link)
        path = []
        while index >= 0:
            name = self.by_index[index]
            path.append(name)
            index = self.joints[name][5]
        return path[::-1]


def _urdf_info(urdf: Path, problems: list[tuple[str, str]]) -> _UrdfInfo | None:
    if not urdf.is_file():
        problems.append(("robot.urdf", f"no file at {urdf}"))
        return None
    import pybullet as p

    client = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(urdf), useFixedBase=True, physicsClientId=client)
        joints = [
            p.getJointInfo(body, i, physicsClientId=client)
            for i in range(p.getNumJoints(body, physicsClientId=client))
        ]
        root = p.getBodyInfo(body, physicsClientId=client)[0].decode()
    except p.error as e:
        problems.append(("robot.urdf", f"pybullet could not load {urdf}: {e}"))
        return None
    finally:
        p.disconnect(physicsClientId=client)
    return _UrdfInfo(root, joints)


def _check_names(info, problems, arm_joints, gripper_joints, ee_link, base_link, camera_link):
    import pybullet as p

    known = ", ".join(info.joints)
    for field_name, joints in (
        ("robot.arm_joints", arm_joints),
        ("robot.gripper_joints", gripper_joints),
    ):
        if not joints and field_name == "robot.arm_joints":
            problems.append((field_name, "no arm joints"))
        for j in joints:
            if j not in info.joints:
                problems.append((field_name, f"joint {j!r} not in URDF (has: {known})"))
            elif info.joints[j][1] not in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC):
                problems.append((field_name, f"joint {j!r} is not revolute or prismatic"))
    links = ", ".join(info.links)
    for field_name, link in (
        ("robot.ee_link", ee_link),
        ("robot.base_link", base_link),
        ("robot.wrist_camera_link", camera_link),
    ):
        if link and link not in info.links:
            problems.append((field_name, f"link {link!r} not in URDF (has: {links})"))
    if any(path == "robot.arm_joints" for path, _ in problems):
        return
    if ee_link in info.links and base_link in info.links:
        below_base = info.path_to(ee_link)
        base_path = info.path_to(base_link)
        if below_base[: len(base_path)] != base_path:
            problems.append(("robot.ee_link", f"{ee_link!r} is not below base_link {base_link!r}"))
            return
        movable = (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC)
        chain = [j for j in below_base[len(base_path) :] if info.joints[j][1] in movable]
        off_chain = [j for j in arm_joints if j not in chain]
        unlisted = [j for j in chain if j not in arm_joints]
        span = f"between {base_link!r} and {ee_link!r}"
        if off_chain:
            problems.append(("robot.arm_joints", f"joints {off_chain} are not {span}"))
        elif unlisted:
            problems.append(("robot.arm_joints", f"joints {unlisted} {span} are missing"))
        elif chain != list(arm_joints):
            problems.append(("robot.arm_joints", f"not in kinematic order (expected {chain})"))


def _check_values(info, problems, field_name, joints, values) -> None:
    if len(values) != len(joints):
        problems.append(
            (field_name, f"{len(joints)} joints need {len(joints)} values, got {len(values)}")
        )
        return
    for j, v in zip(joints, values, strict=True):
        if j not in info.joints:
            continue
        lower, upper = info.joints[j][2:4]
        if upper >= lower and not lower - 1e-9 <= v <= upper + 1e-9:
            problems.append((field_name, f"joint {j!r}: {v} outside its limits [{lower}, {upper}]"))


def _raise_if(problems: list[tuple[str, str]]) -> None:
    if problems:
        raise InvalidInput(
            "; ".join(f"{path}: {message}" for path, message in problems),
            errors=[{"path": path, "message": message} for path, message in problems],
        )
