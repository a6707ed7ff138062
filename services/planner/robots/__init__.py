"""Robot models as data: the built-in xArm7 (converted from robosuite's MJCF) and Franka
Panda (pybullet_data), user robots registered by URDF, and batched forward kinematics."""

from services.planner.robots.registry import get_robot, list_robots, register_robot

__all__ = ["get_robot", "list_robots", "register_robot"]
