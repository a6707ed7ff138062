"""Scene validation: every problem of a composed scene at once (unknown robot or asset, out of
reach, interpenetrating, unsupported, a fixed camera that misses the workspace), each as a
{path, message} a user can act on. Robot base frame, meters."""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pybullet as p
from pybullet_utils.bullet_client import BulletClient

from services.assets import AssetUnavailable, get_asset
from services.core.camera import pose_to_matrix, project_points
from services.core.errors import InvalidInput
from services.core.geometry import rotation_from_wxyz
from services.core.robot import RobotConfig
from services.core.scene import SceneDescription, SceneObject
from services.robots import get_robot
from services.scene.bodies import add_object

# Validation tolerances (meters).
PENETRATION_TOLERANCE_M = 0.002
RESTING_TOLERANCE_M = 0.005


def validate_scene(scene: SceneDescription, *, robot: RobotConfig | None = None) -> None:
    """Raise InvalidInput with one {path, message} per problem: unknown robot or asset, an
    object beyond the robot's reach, interpenetrating objects (collision shapes closer than
    -2 mm), an object neither on the support (bottom within 5 mm of its top, centre over it)
    nor resting on another object, and a fixed camera that does not see the workspace centre
    (the objects' mean position, else the support's top centre)."""
    errors: list[dict] = []
    if robot is None:
        try:
            robot = get_robot(scene.robot.name)
        except InvalidInput as exc:
            errors.extend(exc.errors or [{"path": "robot.name", "message": exc.message}])
    if robot is not None and len(scene.robot.capture_joint_positions) != len(robot.arm_joints):
        errors.append(
            {
                "path": "robot.capture_joint_positions",
                "message": f"{robot.name} has {len(robot.arm_joints)} arm joints, got "
                f"{len(scene.robot.capture_joint_positions)}",
            }
        )
    known: list[int] = []
    for i, obj in enumerate(scene.objects):
        try:
            get_asset(obj.asset, path=f"objects[{i}].asset")
            known.append(i)
        except InvalidInput as exc:
            errors.extend(exc.errors)
        except AssetUnavailable as exc:
            errors.append({"path": f"objects[{i}].asset", "message": str(exc)})
        if obj.name in ("robot", "ground", scene.support.name):
            errors.append({"path": f"objects[{i}].name", "message": f"{obj.name!r} is reserved"})
    if robot is not None:
        base = np.asarray(scene.robot.base_pose.position)
        for i, obj in enumerate(scene.objects):
            distance = float(np.linalg.norm(np.asarray(obj.initial_pose.position) - base))
            if distance > robot.reach_m:
                errors.append(
                    {
                        "path": f"objects[{i}].initial_pose.position",
                        "message": f"{obj.name} is {distance:.3f} m from the robot base, beyond "
                        f"{robot.name}'s reach of {robot.reach_m:.2f} m",
                    }
                )
    errors.extend(_geometry_errors(scene, known))
    errors.extend(_camera_errors(scene))
    if errors:
        summary = "; ".join(f"{e['path']}: {e['message']}" for e in errors[:5])
        raise InvalidInput(f"scene is invalid: {summary}", errors=errors)


def _geometry_errors(scene: SceneDescription, indices: list[int]) -> list[dict]:
    """Interpenetration and resting checks on the objects whose assets are known."""
    errors: list[dict] = []
    client = BulletClient(connection_mode=p.DIRECT)
    try:
        bodies = {
            i: add_object(client, scene.objects[i], index=i, visuals=False, static=True)
            for i in indices
        }

        def distance(i: int, j: int, within: float) -> float | None:
            points = client.getClosestPoints(bodies[i], bodies[j], distance=within)
            return min((pt[8] for pt in points), default=None)

        for i, j in combinations(indices, 2):
            d = distance(i, j, 0.0)
            if d is not None and d < -PENETRATION_TOLERANCE_M:
                errors.append(
                    {
                        "path": f"objects[{i}].initial_pose",
                        "message": f"{scene.objects[i].name} interpenetrates objects[{j}] "
                        f"({scene.objects[j].name}) by {-d * 1000:.1f} mm",
                    }
                )
        support = scene.support
        for i in indices:
            obj = scene.objects[i]
            bottom = _object_bottom(obj)
            centre = np.asarray(obj.initial_pose.position)
            over = all(
                abs(centre[k] - support.center_xy[k]) <= support.size_m[k] / 2 for k in (0, 1)
            )
            gap = bottom - support.top_z
            if over and abs(gap) <= RESTING_TOLERANCE_M:
                continue
            below = [
                j
                for j in indices
                if j != i and scene.objects[j].initial_pose.position[2] < centre[2]
            ]
            if any(distance(i, j, RESTING_TOLERANCE_M) is not None for j in below):
                continue
            path = f"objects[{i}].initial_pose.position"
            if not over:
                message = f"{obj.name} is not over the support {support.name!r}"
            elif gap < 0:
                message = (
                    f"{obj.name} sinks {-gap * 1000:.1f} mm into the support "
                    f"(top z={support.top_z:.3f})"
                )
            else:
                message = (
                    f"{obj.name} floats {gap * 1000:.1f} mm above the support "
                    f"(top z={support.top_z:.3f}) and rests on no other object"
                )
            errors.append({"path": path, "message": message})
    finally:
        client.disconnect()
    return errors


def _object_bottom(obj: SceneObject) -> float:
    """Lowest z (m) of the object's scaled, posed collision pieces."""
    asset = get_asset(obj.asset)
    scale = asset.scale_for(obj.size_m)
    rot = rotation_from_wxyz(obj.initial_pose.orientation_wxyz, rounding="scipy")
    lowest = min(float((rot @ (hull * scale).T)[2].min()) for hull in asset.collision_hulls)
    return obj.initial_pose.position[2] + lowest


def _camera_errors(scene: SceneDescription) -> list[dict]:
    camera = scene.cameras.fixed
    if scene.objects:
        centre = np.mean([o.initial_pose.position for o in scene.objects], axis=0)
        what = "the objects' centre"
    else:
        centre = np.array([*scene.support.center_xy, scene.support.top_z])
        what = "the support's centre"
    intr = camera.intrinsics
    uv = project_points(centre, intr, pose_to_matrix(camera.extrinsics))[0]
    point = "(" + ", ".join(f"{v:.2f}" for v in centre) + ")"
    if np.isnan(uv).any():
        message = f"the fixed camera looks away from the workspace: {what} {point} is behind it"
    elif not (0 <= uv[0] < intr.width and 0 <= uv[1] < intr.height):
        message = (
            f"the fixed camera looks away from the workspace: {what} {point} projects to "
            f"pixel ({uv[0]:.0f}, {uv[1]:.0f}), outside its {intr.width}x{intr.height} image"
        )
    else:
        return []
    return [{"path": "cameras.fixed.extrinsics", "message": message}]


__all__ = ["PENETRATION_TOLERANCE_M", "RESTING_TOLERANCE_M", "validate_scene"]
