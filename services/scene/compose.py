"""Scene composition: a workspace manifest becomes a scene description (robot, derived support
surface, objects with categories, colours, masses and regions, cameras, instruction). Robot base
frame, meters, wxyz."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from services.assets import asset_spec, color_from_name
from services.assets.library import MESH_SUFFIXES
from services.core.errors import InvalidInput
from services.core.geometry import rotation_from_wxyz
from services.core.manifest import ObjectSpec, WorkspaceManifest, parse_manifest
from services.core.scene import SceneDescription, SceneObject, SceneRobot, Support

# Support derivation: margin (m) around the objects and regions, and the box's thickness.
SUPPORT_MARGIN_M = 0.10
SUPPORT_THICKNESS_M = 0.05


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
    rot = rotation_from_wxyz(orientation_wxyz, rounding="scipy")
    return np.abs(rot) @ (np.asarray(size_m, dtype=np.float64) / 2)


def compose_manifest_file(manifest_path: str | Path) -> SceneDescription:
    """The scene of a manifest file; mesh-file assets given as relative paths are taken
    relative to the manifest. Not validated (see `services.scene.validate`)."""
    manifest_path = Path(manifest_path)
    manifest = parse_manifest(manifest_path.read_text())
    return compose_scene(absolute_mesh_paths(manifest, manifest_path.resolve().parent))


def absolute_mesh_paths(manifest: WorkspaceManifest, base: Path) -> WorkspaceManifest:
    """The manifest with relative mesh-file assets made absolute against `base`."""
    objects: list[ObjectSpec] = []
    for spec in manifest.objects:
        asset = spec.asset
        if asset.lower().endswith(MESH_SUFFIXES) and not Path(asset).expanduser().is_absolute():
            asset = str(base / asset)
        objects.append(spec.model_copy(update={"asset": asset}))
    return manifest.model_copy(update={"objects": objects})


__all__ = [
    "absolute_mesh_paths",
    "compose_manifest_file",
    "compose_scene",
    "derive_support",
    "world_half_extents",
]
