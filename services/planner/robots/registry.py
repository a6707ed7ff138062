"""The registry of robot models by name. Built-ins are created on first use."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from services.core.errors import InvalidInput
from services.core.robot import RobotConfig

_BUILTINS: dict[str, Callable[[], RobotConfig]] = {}
_ROBOTS: dict[str, RobotConfig] = {}


def builtin(name: str):
    """Decorator registering a factory for a built-in robot (called lazily)."""

    def wrap(factory: Callable[[], RobotConfig]):
        _BUILTINS[name] = factory
        return factory

    return wrap


def register_robot(config: RobotConfig) -> RobotConfig:
    _ROBOTS[config.name] = config
    return config


def list_robots() -> list[str]:
    _load_builtins()
    return sorted(set(_BUILTINS) | set(_ROBOTS))


def get_robot(name: str) -> RobotConfig:
    """The robot called `name`; raises InvalidInput naming the known robots otherwise."""
    _load_builtins()
    if name in _ROBOTS:
        return _ROBOTS[name]
    if name in _BUILTINS:
        return register_robot(_BUILTINS[name]())
    raise InvalidInput(
        f"unknown robot {name!r}; known: {', '.join(list_robots())}",
        errors=[{"path": "robot.name", "message": f"unknown robot {name!r}"}],
    )


def _load_builtins() -> None:
    from services.planner.robots import panda  # noqa: F401  (registers itself)


def pybullet_data_path() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())
