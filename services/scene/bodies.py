"""A scene object as a pybullet body: its asset's convex collision pieces scaled to the object's
metric size, optionally with its visual mesh and colour. The validator and the pybullet world
both build objects with this one function."""

from __future__ import annotations

import pybullet as p
from pybullet_utils.bullet_client import BulletClient

from services.assets import get_asset, rgba
from services.core.geometry import wxyz_to_xyzw
from services.core.scene import SceneObject

_OBJECT_FRICTION = {"lateralFriction": 1.0, "spinningFriction": 0.002, "rollingFriction": 0.002}


def add_object(
    client: BulletClient, obj: SceneObject, *, index: int, visuals: bool, static: bool = False
) -> int:
    """One scene object: its asset's convex pieces scaled per axis to obj.size_m at
    obj.initial_pose; dynamic with obj.mass_kg when movable (and not `static`)."""
    asset = get_asset(obj.asset, path=f"objects[{index}].asset")
    scale = asset.scale_for(obj.size_m).tolist()
    pieces = [str(path) for path in asset.collision_meshes]
    col = client.createCollisionShapeArray(
        shapeTypes=[p.GEOM_MESH] * len(pieces), fileNames=pieces, meshScales=[scale] * len(pieces)
    )
    vis = -1
    if visuals:
        wanted = obj.color or asset.default_color
        if asset.texture_color is None:
            color = rgba(wanted)
        elif wanted in (None, asset.texture_color):
            color = (1.0, 1.0, 1.0, 1.0)
        else:  # tint the texture: a white scan stands in for an object of another colour
            color = rgba(wanted)
        vis = client.createVisualShape(
            p.GEOM_MESH, fileName=str(asset.visual_mesh), meshScale=scale, rgbaColor=list(color)
        )
    mass = obj.mass_kg if obj.movable and not static else 0.0
    body = client.createMultiBody(
        baseMass=mass,
        baseCollisionShapeIndex=col,
        baseVisualShapeIndex=vis,
        basePosition=list(obj.initial_pose.position),
        baseOrientation=wxyz_to_xyzw(obj.initial_pose.orientation_wxyz),
    )
    sx, sy, sz = obj.size_m
    inertia = [
        mass / 12 * (sy * sy + sz * sz),
        mass / 12 * (sx * sx + sz * sz),
        mass / 12 * (sx * sx + sy * sy),
    ]
    client.changeDynamics(body, -1, localInertiaDiagonal=inertia, **_OBJECT_FRICTION)
    return body
