"""Scene composition: a workspace manifest becomes a scene description (robot, derived support
surface, objects with categories, colours, masses and regions, cameras, instruction), which is
validated geometrically and previewed from the fixed camera. Robot base frame, meters, wxyz."""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from services.core.errors import InvalidInput
from services.core.manifest import ObjectSpec, WorkspaceManifest, parse_manifest
from services.core.robot import RobotConfig
from services.core.scene import SceneDescription, SceneObject, SceneRobot, Support
from services.planner.assets import AssetUnavailable, asset_spec, color_from_name, get_asset
from services.planner.assets.library import MESH_SUFFIXES

# Support derivation: margin (m) around the objects and regions, and the box's thickness.
SUPPORT_MARGIN_M = 0.10
SUPPORT_THICKNESS_M = 0.05
# Validation tolerances (meters).
PENETRATION_TOLERANCE_M = 0.002
RESTING_TOLERANCE_M = 0.005


def compose_scene(manifest: WorkspaceManifest) -> SceneDescription:
    """The scene a manifest describes. Categories, colours ("blue_block" -> blue, else the
    asset's) and masses (the asset's, scaled by volume) come from the asset library; unknown
    assets get category "object" here and are reported by validate_scene. The support is a
    box under the objects whose top is at the lowest object bottom, covering the objects and
    the randomisation regions with a margin."""
    regions = manifest.randomisation
    objects = []
    for i, spec in enumerate(manifest.objects):
        category, color, mass = "object", color_from_name(spec.name), 0.1
        try:
            info = asset_spec(spec.asset, path=f"objects[{i}].asset")
        except InvalidInput:
            info = None
        if info is not None:
            category = info.category
            color = color or info.default_color
            mass = float(np.clip(info.mass_for(spec.size_m), 0.005, 5.0))
        region = None
        if spec.movable and regions is not None:
            region = regions.per_object.get(spec.name, regions.region)
        objects.append(
            SceneObject(
                name=spec.name,
                asset=spec.asset,
                category=category,
                color=color,
                size_m=spec.size_m,
                initial_pose=spec.initial_pose,
                movable=spec.movable,
                mass_kg=round(mass, 4),
                region=region,
            )
        )
    return SceneDescription(
        robot=SceneRobot(
            name=manifest.robot.name,
            base_pose=manifest.robot.base_pose,
            capture_joint_positions=list(manifest.robot.capture_joint_positions),
        ),
        support=derive_support(manifest),
        objects=objects,
        cameras=manifest.cameras,
        instruction=manifest.instruction,
    )


def derive_support(manifest: WorkspaceManifest) -> Support:
    """A table under the manifest's objects: top at the lowest object bottom (or the robot
    base height without objects), covering the object footprints and each movable object's
    randomisation region grown by its footprint, plus SUPPORT_MARGIN_M."""
    lo, hi, bottoms = [], [], []
    rand = manifest.randomisation
    for spec in manifest.objects:
        half = world_half_extents(spec.size_m, spec.initial_pose.orientation_wxyz)
        centre = np.asarray(spec.initial_pose.position)
        lo.append(centre[:2] - half[:2])
        hi.append(centre[:2] + half[:2])
        bottoms.append(centre[2] - half[2])
        if spec.movable and rand is not None:
            region = rand.per_object.get(spec.name, rand.region)
            footprint = float(np.linalg.norm(half[:2]))  # any yaw
            lo.append(np.array([region.x[0], region.y[0]]) - footprint)
            hi.append(np.array([region.x[1], region.y[1]]) + footprint)
    if not lo:
        return Support(top_z=manifest.robot.base_pose.position[2])
    lo_xy = np.min(lo, axis=0) - SUPPORT_MARGIN_M
    hi_xy = np.max(hi, axis=0) + SUPPORT_MARGIN_M
    size = hi_xy - lo_xy
    return Support(
        size_m=(round(float(size[0]), 4), round(float(size[1]), 4), SUPPORT_THICKNESS_M),
        center_xy=tuple(round(float(v), 4) for v in (lo_xy + hi_xy) / 2),
        top_z=round(float(min(bottoms)), 5),
    )


def world_half_extents(size_m, orientation_wxyz) -> npt.NDArray[np.float64]:
    """Half extents (3,) in the robot base frame of a box of `size_m` (object frame) rotated
    by `orientation_wxyz`: the axis-aligned box around the rotated box."""
    w, x, y, z = orientation_wxyz
    rot = Rotation.from_quat([x, y, z, w]).as_matrix()
    return np.abs(rot) @ (np.asarray(size_m, dtype=np.float64) / 2)


def validate_scene(scene: SceneDescription, *, robot: RobotConfig | None = None) -> None:
    """Raise InvalidInput with one {path, message} per problem: unknown robot or asset, an
    object beyond the robot's reach, interpenetrating objects (collision shapes closer than
    -2 mm), an object neither on the support (bottom within 5 mm of its top, centre over it)
    nor resting on another object, and a fixed camera that does not see the workspace centre
    (the objects' mean position, else the support's top centre)."""
    from services.planner.robots import get_robot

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
    import pybullet as p
    from pybullet_utils.bullet_client import BulletClient

    from services.planner.sim.world import add_object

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
    w, x, y, z = obj.initial_pose.orientation_wxyz
    rot = Rotation.from_quat([x, y, z, w]).as_matrix()
    lowest = min(float((rot @ (hull * scale).T)[2].min()) for hull in asset.collision_hulls)
    return obj.initial_pose.position[2] + lowest


def _camera_errors(scene: SceneDescription) -> list[dict]:
    from services.planner.sim.capture_camera import pose_to_matrix, project_points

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


def render_preview(scene: SceneDescription, png_path: str | Path, *, joint_positions=None) -> Path:
    """PNG of the scene seen by the fixed camera (exact intrinsics and extrinsics, pybullet
    TinyRenderer), the arm at `joint_positions` (default the capture joints)."""
    from PIL import Image

    from services.planner.sim.world import World

    png_path = Path(png_path)
    with World(scene, visuals=True) as world:
        world.set_arm(
            scene.robot.capture_joint_positions if joint_positions is None else joint_positions
        )
        image = world.render_camera(scene.cameras.fixed.intrinsics, scene.cameras.fixed.extrinsics)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image.rgb).save(png_path)
    return png_path


def compose_main(manifest_path: str | Path, out_dir: str | Path) -> tuple[Path, Path]:
    """`dream scene compose MANIFEST --out DIR`: compose and validate the manifest's scene,
    write DIR/scene.json and DIR/preview.png, return their paths. Mesh-file assets given as
    relative paths are taken relative to the manifest. Raises InvalidInput when invalid."""
    manifest_path = Path(manifest_path)
    manifest = parse_manifest(manifest_path.read_text())
    manifest = _absolute_mesh_paths(manifest, manifest_path.resolve().parent)
    scene = compose_scene(manifest)
    validate_scene(scene)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scene_path = out / "scene.json"
    scene_path.write_text(scene.model_dump_json(indent=2) + "\n")
    return scene_path, render_preview(scene, out / "preview.png")


def _absolute_mesh_paths(manifest: WorkspaceManifest, base: Path) -> WorkspaceManifest:
    objects: list[ObjectSpec] = []
    for spec in manifest.objects:
        asset = spec.asset
        if asset.lower().endswith(MESH_SUFFIXES) and not Path(asset).expanduser().is_absolute():
            asset = str(base / asset)
        objects.append(spec.model_copy(update={"asset": asset}))
    return manifest.model_copy(update={"objects": objects})


__all__ = [
    "compose_main",
    "compose_scene",
    "derive_support",
    "render_preview",
    "validate_scene",
    "world_half_extents",
]
