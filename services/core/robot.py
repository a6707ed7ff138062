"""A robot as data: URDF + the few facts planning, simulation and rendering need (arm and
gripper joints, TCP, home, velocity limits, wrist-camera mount). Radians, meters, wxyz."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class RobotConfig:
    """Static description of one robot model.

    urdf: path of a URDF pybullet loads (meshes resolvable from it).
    arm_joints / gripper_joints: joint names in the URDF, arm in kinematic order.
    gripper_open / gripper_closed: one target per gripper joint (its own sign convention).
    ee_link: the flange link; tcp_xyz / tcp_wxyz: the tool centre point in the ee_link frame.
    home: arm joint angles every episode starts from.
    joint_velocity_limits: rad/s per arm joint.
    wrist_camera_link: the link the wrist camera's hand-eye transform is expressed in.
    """

    name: str
    urdf: Path
    base_link: str
    arm_joints: tuple[str, ...]
    gripper_joints: tuple[str, ...]
    gripper_open: tuple[float, ...]
    gripper_closed: tuple[float, ...]
    ee_link: str
    home: tuple[float, ...]
    joint_velocity_limits: tuple[float, ...]
    tcp_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tcp_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    wrist_camera_link: str = ""
    gripper_max_force: float = 40.0  # newtons per finger joint
    reach_m: float = 0.8  # conservative workspace radius from the base, for validation
    extra: dict = field(default_factory=dict)

    def gripper_positions(self, open_fraction: float) -> tuple[float, ...]:
        """Gripper joint positions for an opening (0 closed .. 1 open, clipped), each joint
        interpolated between its gripper_closed and gripper_open value."""
        f = min(max(float(open_fraction), 0.0), 1.0)
        return tuple(
            c + f * (o - c) for c, o in zip(self.gripper_closed, self.gripper_open, strict=True)
        )

    def __post_init__(self) -> None:
        n = len(self.arm_joints)
        if n == 0:
            raise ValueError(f"robot {self.name}: no arm joints")
        if len(self.home) != n or len(self.joint_velocity_limits) != n:
            raise ValueError(f"robot {self.name}: home and velocity limits need {n} values")
        g = len(self.gripper_joints)
        if len(self.gripper_open) != g or len(self.gripper_closed) != g:
            raise ValueError(f"robot {self.name}: gripper open/closed need {g} values")
        if any(v <= 0 for v in self.joint_velocity_limits):
            raise ValueError(f"robot {self.name}: velocity limits must be positive")
