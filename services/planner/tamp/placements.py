"""Placement sampling streams: upright object poses resting on a support surface or inside
a container's footprint (the heuristic placement sampler of the planner), and re-randomised
initial poses inside a scene object's randomisation region. Robot base frame, meters, wxyz."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from services.core.geometry import yaw_of
from services.core.manifest import Region
from services.core.scene import SceneObject
from services.planner.taskspec.vocabulary import BodyState

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PoseSet:
    """N object poses: positions (N, 3) m (centre of the extents box) and orientations
    (N, 4) wxyz, robot base frame."""

    positions: Array
    orientations_wxyz: Array

    def __post_init__(self) -> None:
        n = len(self.positions)
        if np.shape(self.positions) != (n, 3) or np.shape(self.orientations_wxyz) != (n, 4):
            raise ValueError("PoseSet needs positions (N, 3) and orientations_wxyz (N, 4)")

    def __len__(self) -> int:
        return len(self.positions)

    def yaws(self) -> Array:
        """(N,) heading (radians) of each pose's x axis about world z."""
        return yaw_of(self.orientations_wxyz, rounding="atan2")


def _yaw_wxyz(yaw: Array) -> Array:
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], 1)


def sample_placements(
    obj_size_m,
    target: BodyState,
    *,
    n: int,
    rng: np.random.Generator,
    kind: Literal["on", "in"] = "on",
    margin_m: float = 0.01,
    floor_m: float = 0.01,
    clearance_m: float = 0.0,
    max_rounds: int = 20,
) -> PoseSet:
    """Up to n upright poses of an object of extents obj_size_m (3,) on or in `target`
    (a BodyState in the robot base frame, upright, any yaw), yaw uniform in [-pi, pi).

    The object's rotated footprint lies inside the target's footprint shrunk by margin_m
    on every side (for "in", include the wall thickness in margin_m). Height: the object's
    bottom at the target's top ("on") or floor_m above the target's bottom ("in"), plus
    clearance_m (a release height). Yaws whose footprint cannot fit are rejected and
    resampled for up to max_rounds rounds, so fewer than n poses (possibly none: the
    object does not fit) is a result, not an error."""
    size = np.asarray(obj_size_m, dtype=np.float64)
    if size.shape != (3,) or np.any(size <= 0):
        raise ValueError(f"obj_size_m must be 3 positive extents (got {obj_size_m!r})")
    if kind not in ("on", "in"):
        raise ValueError(f"kind must be 'on' or 'in' (got {kind!r})")
    if n < 0 or margin_m < 0 or floor_m < 0 or clearance_m < 0 or max_rounds < 1:
        raise ValueError("n, margin_m, floor_m, clearance_m must be >= 0, max_rounds >= 1")
    lo, hi = target.aabb()
    base_z = hi[2] if kind == "on" else lo[2] + floor_m
    z = base_z + size[2] / 2 + clearance_m
    target_yaw = yaw_of(target.orientation_wxyz, rounding="atan2")
    half_target = np.asarray(target.size_m[:2], dtype=np.float64) / 2 - margin_m
    centre = np.asarray(target.position[:2], dtype=np.float64)
    rot = np.array(
        [
            [math.cos(target_yaw), -math.sin(target_yaw)],
            [math.sin(target_yaw), math.cos(target_yaw)],
        ]
    )

    positions, yaws = [], []
    need = n
    for _ in range(max_rounds):
        if need <= 0:
            break
        yaw = rng.uniform(-math.pi, math.pi, size=2 * need)
        rel = yaw - target_yaw
        c, s = np.abs(np.cos(rel)), np.abs(np.sin(rel))
        # Half extents of the object's footprint along the target's axes.
        half_obj = np.stack(
            [c * size[0] / 2 + s * size[1] / 2, s * size[0] / 2 + c * size[1] / 2], axis=1
        )
        room = half_target[None, :] - half_obj
        ok = np.all(room >= 0, axis=1)
        room, yaw = room[ok][:need], yaw[ok][:need]
        local = rng.uniform(-1.0, 1.0, size=(len(yaw), 2)) * room
        xy = centre[None, :] + local @ rot.T
        positions.append(np.column_stack([xy, np.full(len(yaw), z)]))
        yaws.append(yaw)
        need -= len(yaw)
    if positions:
        pos, yaw = np.concatenate(positions), np.concatenate(yaws)
    else:
        pos, yaw = np.zeros((0, 3)), np.zeros(0)
    return PoseSet(pos, _yaw_wxyz(yaw))


def sample_region_poses(
    obj: SceneObject, region: Region | None, n: int, rng: np.random.Generator
) -> PoseSet:
    """n re-randomised initial poses of `obj` (robot base frame): centre x, y uniform in
    the region's box, heading uniform in its yaw range (absolute, about world z), height
    and tilt (e.g. a banana lying on its side) kept from the initial pose. `region`
    defaults to obj.region; an object without one keeps its initial pose n times."""
    if n < 0:
        raise ValueError(f"n must be >= 0 (got {n})")
    region = region if region is not None else obj.region
    pose = obj.initial_pose
    w, x, y, z = pose.orientation_wxyz
    initial = Rotation.from_quat([x, y, z, w])
    if region is None:
        return PoseSet(np.tile(pose.position, (n, 1)), np.tile(pose.orientation_wxyz, (n, 1)))
    xs = rng.uniform(*region.x, size=n)
    ys = rng.uniform(*region.y, size=n)
    yaw = rng.uniform(*region.yaw, size=n)
    # Keep the tilt: strip the initial heading (intrinsic ZYX: yaw first), then turn.
    initial_yaw = yaw_of(pose.orientation_wxyz)
    tilt = Rotation.from_euler("Z", -initial_yaw) * initial
    turned = Rotation.from_euler("Z", yaw[:, None]) * tilt
    xyzw = turned.as_quat().reshape(n, 4)
    wxyz = xyzw[:, [3, 0, 1, 2]]
    wxyz *= np.where(wxyz[:, :1] < 0, -1.0, 1.0)
    positions = np.column_stack([xs, ys, np.full(n, pose.position[2])])
    return PoseSet(positions, wxyz)


__all__ = ["PoseSet", "sample_placements", "sample_region_poses"]
