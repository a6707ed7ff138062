"""Scene factories: a valid block-and-bowl manifest (xarm7, fixed + wrist cameras) with
overrides, its composed scene, and small helpers to edit one object or read error paths."""

from __future__ import annotations

import copy

import pytest

from services.core.camera import look_at, matrix_to_pose
from services.core.manifest import parse_manifest
from services.core.scene import SceneDescription
from services.scene import compose_scene

# The bowl scan's native height is 70.7 mm; a 60 mm tall instance squashes it a little.
BOWL_SIZE = (0.16, 0.16, 0.06)


def fixed_camera_pose(eye=(1.1, 0.0, 0.65), target=(0.5, 0.0, 0.0)) -> dict:
    return matrix_to_pose(look_at(eye, target)).model_dump()


def make_manifest_dict(**overrides) -> dict:
    """A Panda workspace: a 4 cm blue block and a (non-movable) red bowl on a table in front
    of the robot, a fixed camera looking at them, a randomisation region. Top-level keys are
    replaced by `overrides`."""
    data = {
        "version": "1",
        "robot": {
            "name": "panda",
            "capture_joint_positions": [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785],
        },
        "cameras": {
            "fixed": {
                "intrinsics": {
                    "width": 320,
                    "height": 240,
                    "fx": 270.0,
                    "fy": 268.0,
                    "cx": 171.5,
                    "cy": 113.0,
                },
                "extrinsics": fixed_camera_pose(),
            },
            "wrist": {
                "intrinsics": {
                    "width": 320,
                    "height": 240,
                    "fx": 200.0,
                    "fy": 200.0,
                    "cx": 160.0,
                    "cy": 120.0,
                },
                "hand_eye": {"position": [0.05, 0.0, 0.04]},
            },
        },
        "objects": [
            {
                "name": "blue_block",
                "asset": "block",
                "size_m": [0.04, 0.04, 0.04],
                "initial_pose": {"position": [0.5, 0.1, 0.02]},
            },
            {
                "name": "red_bowl",
                "asset": "red_bowl",
                "size_m": list(BOWL_SIZE),
                "initial_pose": {"position": [0.5, -0.15, BOWL_SIZE[2] / 2]},
                "movable": False,
            },
        ],
        "randomisation": {"region": {"x": [0.4, 0.6], "y": [-0.2, 0.2]}},
        "instruction": "put the blue block into the red bowl",
    }
    data.update(copy.deepcopy(overrides))
    return data


def make_scene(*, support: dict | None = None, **overrides) -> SceneDescription:
    """The composed scene of make_manifest_dict(**overrides); `support` fields replace the
    derived support's."""
    scene = compose_scene(parse_manifest(make_manifest_dict(**overrides)))
    if support:
        scene = scene.model_copy(update={"support": scene.support.model_copy(update=support)})
    return scene


def with_object(index: int, **fields) -> list[dict]:
    """make_manifest_dict()'s objects with fields of objects[index] replaced."""
    objects = make_manifest_dict()["objects"]
    objects[index].update(fields)
    return objects


def error_paths(exc: pytest.ExceptionInfo) -> list[str]:
    return [e["path"] for e in exc.value.errors]


# --- composition ---------------------------------------------------------------------------


