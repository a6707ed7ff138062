"""Object-centric subtasks of a source demonstration, cut at the plan's own annotations (not
heuristics): per pick-and-place, a grasp subtask (the Pick frames: approach, close, lift;
relative to the picked object) and a place subtask (the Place frames: lower, open,
retreat; relative to the target). Free and holding moves between them, the terminal
homing move and the final settle are not copied: bridges replace them."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.planner.tamp.demos import SourceDemo

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Subtask:
    """Frames [start, stop) of a demo whose end-effector motion is defined relative to
    `ref` (an object name). kind: "grasp" or "place"; obj: the manipulated object; step:
    the skeleton step index the frames are annotated with."""

    kind: str
    obj: str
    ref: str
    start: int
    stop: int
    step: int

    def __len__(self) -> int:
        return self.stop - self.start


def _runs(values: npt.NDArray) -> list[tuple[int, int, int]]:
    """(value, start, stop) runs of equal consecutive values."""
    out, start = [], 0
    for i in range(1, len(values) + 1):
        if i == len(values) or values[i] != values[start]:
            out.append((int(values[start]), start, i))
            start = i
    return out


def skeleton_steps(skeleton: str) -> list[tuple[str, tuple[str, ...]]]:
    """Parse a skeleton's text ("[MoveFree(q0, ?q1), Pick(blue_block, ?g2, ?q1), ...]") into
    (operator, args) per step."""
    body = skeleton.strip()
    if not (body.startswith("[") and body.endswith("]")):
        raise ValueError(f"not a skeleton: {skeleton!r}")
    out = []
    for part in re.findall(r"(\w+)\(([^)]*)\)", body[1:-1]):
        op, args = part
        out.append((op, tuple(a.strip() for a in args.split(",") if a.strip())))
    return out


def segment_subtasks(demo: SourceDemo) -> list[Subtask]:
    """The grasp / place subtasks of `demo` in order, from its per-frame step annotations
    and its skeleton (Pick(obj, ...), Place(obj, grasp, placement, target, conf)). Raises
    ValueError when the annotations do not show a Pick then a Place for each object."""
    steps = skeleton_steps(demo.skeleton)
    out: list[Subtask] = []
    for step, start, stop in _runs(demo.step):
        if not 0 <= step < len(steps):
            continue  # homing after the last step
        op, args = steps[step]
        if op == "Pick":
            out.append(Subtask("grasp", args[0], args[0], start, stop, step))
        elif op == "Place":
            out.append(Subtask("place", args[0], args[3], start, stop, step))
    kinds = [s.kind for s in out]
    if not out or kinds != ["grasp", "place"] * (len(out) // 2):
        raise ValueError(f"demo {demo.episode}: annotations give {kinds}, not pick/place pairs")
    return out


__all__ = ["Subtask", "segment_subtasks", "skeleton_steps"]
