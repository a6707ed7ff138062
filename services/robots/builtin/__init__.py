"""The built-in robots by name: factories the registry calls on first use (the xArm7's converts
robosuite's MJCF once and caches the URDF)."""

from collections.abc import Callable

from services.core.robot import RobotConfig
from services.robots.builtin import panda, xarm7

BUILTIN_ROBOTS: dict[str, Callable[[], RobotConfig]] = {"panda": panda.panda, "xarm7": xarm7.xarm7}

__all__ = ["BUILTIN_ROBOTS"]
