"""The scene description: everything needed to instantiate the compact geometric world
(robot, support surface, movable and static objects, randomisation regions, deployment
cameras, instruction) with no per-task code. Poses in the robot base frame, meters, wxyz."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from services.core.manifest import Cameras, Pose, Region, _Model

PositiveFloat = Annotated[float, Field(gt=0)]


class SceneRobot(_Model):
    name: str
    base_pose: Pose = Pose(position=(0.0, 0.0, 0.0))
    capture_joint_positions: list[float]


class Support(_Model):
    """The surface objects rest on: a box whose top face is at `top_z` (robot base frame)."""

    name: str = "table"
    size_m: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (1.2, 1.6, 0.05)
    center_xy: tuple[float, float] = (0.45, 0.0)
    top_z: float = 0.0
    friction: Annotated[float, Field(gt=0, le=5)] = 0.8


class SceneObject(_Model):
    name: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")]
    asset: str = Field(description="asset library name, or a path to a mesh file")
    category: str = Field(default="object", description="fruit, block, container, plate, ...")
    color: str | None = None
    size_m: tuple[PositiveFloat, PositiveFloat, PositiveFloat]
    initial_pose: Pose
    movable: bool = True
    mass_kg: PositiveFloat = 0.1
    region: Region | None = Field(default=None, description="where augmentation may place it")
    attributes: dict[str, Any] = Field(default_factory=dict)


class SceneDescription(_Model):
    version: Literal["1"] = "1"
    robot: SceneRobot
    support: Support = Support()
    objects: list[SceneObject] = Field(default_factory=list, max_length=64)
    cameras: Cameras
    instruction: str

    @model_validator(mode="after")
    def _unique_names(self):
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError("object names must be unique")
        return self

    def object(self, name: str) -> SceneObject:
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise KeyError(name)


def scene_json_schema() -> dict[str, Any]:
    return SceneDescription.model_json_schema()
