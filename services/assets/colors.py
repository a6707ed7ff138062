"""Named colours objects are called by ("blue_block"), as RGBA in 0..1."""

from __future__ import annotations

import re

COLOR_RGBA: dict[str, tuple[float, float, float, float]] = {
    "red": (0.80, 0.12, 0.12, 1.0),
    "green": (0.15, 0.62, 0.20, 1.0),
    "blue": (0.15, 0.30, 0.85, 1.0),
    "yellow": (0.95, 0.82, 0.15, 1.0),
    "orange": (0.95, 0.50, 0.10, 1.0),
    "purple": (0.50, 0.20, 0.65, 1.0),
    "pink": (0.95, 0.55, 0.70, 1.0),
    "brown": (0.45, 0.28, 0.15, 1.0),
    "black": (0.08, 0.08, 0.08, 1.0),
    "white": (0.93, 0.93, 0.90, 1.0),
    "gray": (0.50, 0.50, 0.50, 1.0),
    "grey": (0.50, 0.50, 0.50, 1.0),
    "cyan": (0.10, 0.75, 0.80, 1.0),
}


def color_from_name(name: str) -> str | None:
    """The first colour word among the tokens of an object or asset name ("blue_block" ->
    "blue", "MugRed" -> None: tokens are split on '_', '-', '.', spaces and digits)."""
    for token in re.split(r"[_\-.\s\d]+", name.lower()):
        if token in COLOR_RGBA:
            return token
    return None


def rgba(color: str | None) -> tuple[float, float, float, float]:
    """RGBA of a colour word; mid grey when unknown or None."""
    return COLOR_RGBA.get(color or "", COLOR_RGBA["gray"])
