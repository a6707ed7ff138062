"""The offline plausibility filter of augmented trials: checks on the recorded frames that
the rubric does not make -- static objects undisturbed, no bumping of an object before it
is grasped, no dragging of a held object along the support, no joint faster than its
limit. Each check returns None (passed) or the reason. Meters, seconds, radians."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.core.scene import SceneDescription
from services.planner.taskspec.recording import SimFrame

# The hand counts as moving sideways above this TCP displacement per frame (meters).
HAND_MOVING_M = 0.002


@dataclass(frozen=True)
class PlausibilityParams:
    """Thresholds: static objects may move static_m, an object not yet grasped bump_m; a
    held object low over the support (bottom within drag_height_m of its top) may slide
    drag_m horizontally; joints may reach velocity_tolerance x their limit."""

    static_m: float = 0.01
    bump_m: float = 0.005
    drag_height_m: float = 0.004
    drag_m: float = 0.01
    velocity_tolerance: float = 1.05

    def __post_init__(self) -> None:
        if min(self.static_m, self.bump_m, self.drag_height_m, self.drag_m) <= 0:
            raise ValueError("plausibility thresholds must be > 0")
        if self.velocity_tolerance < 1:
            raise ValueError("velocity_tolerance must be >= 1")


def _positions(frames: Sequence[SimFrame], name: str) -> np.ndarray:
    return np.array([f.objects[name][0] for f in frames], dtype=np.float64)


def static_objects_disturbed(
    frames: Sequence[SimFrame], manipulated: frozenset[str], params: PlausibilityParams
) -> str | None:
    """Objects the task does not move stay within static_m of their first position."""
    for name in frames[0].objects:
        if name in manipulated:
            continue
        moved = np.linalg.norm(_positions(frames, name) - frames[0].objects[name][0], axis=1)
        if moved.max() > params.static_m:
            return f"static_disturbed: {name} moved {moved.max() * 100:.1f} cm"
    return None


def bumped_before_grasp(
    frames: Sequence[SimFrame], manipulated: frozenset[str], params: PlausibilityParams
) -> str | None:
    """Each manipulated object stays within bump_m of its start until it is first pinched."""
    for name in sorted(manipulated):
        grasped = [i for i, f in enumerate(frames) if name in f.finger_contacts]
        until = grasped[0] if grasped else len(frames)
        if until == 0:
            continue
        moved = np.linalg.norm(
            _positions(frames[:until], name) - frames[0].objects[name][0], axis=1
        )
        if moved.max() > params.bump_m:
            return f"pre_grasp_bump: {name} moved {moved.max() * 1000:.0f} mm before its grasp"
    return None


def dragged_along_support(
    frames: Sequence[SimFrame], scene: SceneDescription, params: PlausibilityParams
) -> str | None:
    """A held object does not slide over the support: while pinched with its bottom within
    drag_height_m of the support's top and the hand moving sideways (more than
    HAND_MOVING_M per frame), its horizontal travel stays under drag_m. A round object
    rolling a little as the fingers close (hand still) is not dragging."""
    top = scene.support.top_z
    tcp = np.array([f.tcp[0] for f in frames], dtype=np.float64)
    hand_moving = np.linalg.norm(np.diff(tcp[:, :2], axis=0), axis=1) > HAND_MOVING_M
    for obj in scene.objects:
        pos = _positions(frames, obj.name)
        low = pos[:, 2] - obj.size_m[2] / 2 < top + params.drag_height_m
        held = np.array([obj.name in f.finger_contacts for f in frames])
        travel = 0.0
        for i in range(1, len(frames)):
            if held[i] and held[i - 1] and low[i] and low[i - 1] and hand_moving[i - 1]:
                travel += float(np.linalg.norm(pos[i, :2] - pos[i - 1, :2]))
        if travel > params.drag_m:
            return f"drag: {obj.name} slid {travel * 100:.1f} cm along the support while held"
    return None


def joint_overspeed(
    frames: Sequence[SimFrame], velocity_limits: Sequence[float], params: PlausibilityParams
) -> str | None:
    """Arm joint speeds (finite differences of the recorded arm positions) stay within
    velocity_tolerance x the limits."""
    q = np.array([f.arm_positions for f in frames], dtype=np.float64)
    t = np.array([f.t for f in frames], dtype=np.float64)
    if len(q) < 2:
        return None
    speed = np.abs(np.diff(q, axis=0)) / np.maximum(np.diff(t), 1e-9)[:, None]
    ratio = speed / np.asarray(velocity_limits, dtype=np.float64)[None, :]
    worst = np.unravel_index(np.argmax(ratio), ratio.shape)
    if ratio[worst] > params.velocity_tolerance:
        return f"overspeed: joint {worst[1]} at {ratio[worst]:.2f} x its limit"
    return None


def check_plausibility(
    frames: Sequence[SimFrame],
    scene: SceneDescription,
    manipulated: frozenset[str],
    velocity_limits: Sequence[float],
    params: PlausibilityParams = PlausibilityParams(),
) -> str | None:
    """The first failed check's reason ("static_disturbed: ...", "pre_grasp_bump: ...",
    "drag: ...", "overspeed: ..."), or None when the trial is plausible."""
    if not frames:
        return "no frames"
    return (
        static_objects_disturbed(frames, manipulated, params)
        or bumped_before_grasp(frames, manipulated, params)
        or dragged_along_support(frames, scene, params)
        or joint_overspeed(frames, velocity_limits, params)
    )


__all__ = [
    "PlausibilityParams",
    "bumped_before_grasp",
    "check_plausibility",
    "dragged_along_support",
    "joint_overspeed",
    "static_objects_disturbed",
]
