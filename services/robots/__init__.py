"""Robot models as data: the built-in xArm7 (converted from robosuite's MJCF) and Franka
Panda (pybullet_data), user robots registered by URDF, and batched forward kinematics."""

from services.robots.link_meshes import LinkMesh, robot_link_meshes
from services.robots.registry import (
    get_robot,
    list_robots,
    register_robot,
    register_robot_from_urdf,
)

__all__ = [
    "LinkMesh",
    "get_robot",
    "list_robots",
    "register_robot",
    "register_robot_from_urdf",
    "robot_link_meshes",
]
