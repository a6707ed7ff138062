"""Franka Panda from pybullet_data (Apache-2.0): 7 revolute arm joints, two prismatic fingers."""

from __future__ import annotations

from pathlib import Path

from services.core.robot import RobotConfig


def pybullet_data_path() -> Path:
    import pybullet_data  # pybullet's data files; only the Panda's factory needs them

    return Path(pybullet_data.getDataPath())


def panda() -> RobotConfig:
    return RobotConfig(
        name="panda",
        urdf=pybullet_data_path() / "franka_panda" / "panda.urdf",
        base_link="panda_link0",
        arm_joints=tuple(f"panda_joint{i}" for i in range(1, 8)),
        gripper_joints=("panda_finger_joint1", "panda_finger_joint2"),
        gripper_open=(0.04, 0.04),
        gripper_closed=(0.0, 0.0),
        ee_link="panda_hand",
        tcp_xyz=(0.0, 0.0, 0.1034),
        home=(0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785),
        joint_velocity_limits=(2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61),
        wrist_camera_link="panda_hand",
        gripper_max_force=70.0,
        reach_m=0.85,
    )
