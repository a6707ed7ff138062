"""Simulation: the pybullet world a scene description instantiates (world.py) and the static
workspace synthetic captures film (capture_*.py). pybullet is imported by those modules only;
`World` and `WorldState` are importable from here lazily."""

from __future__ import annotations

from typing import Any

__all__ = ["World", "WorldState"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from services.planner.sim import world

        return getattr(world, name)
    raise AttributeError(name)
