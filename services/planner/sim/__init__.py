"""Simulation: the pybullet world a scene description instantiates (world.py). pybullet is
imported by that module only; `World` and `WorldState` are importable from here lazily."""

from __future__ import annotations

from typing import Any

__all__ = ["World", "WorldState"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from services.planner.sim import world

        return getattr(world, name)
    raise AttributeError(name)
