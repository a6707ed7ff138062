"""Unit tests of scene composition (services/planner/scene_compose.py): the derived support,
categories, colours and regions; one test per validation error with its JSON path; the
preview's exact camera model; and compose_main's files. Holds the make_scene factory."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from services.core.errors import InvalidInput
from services.core.manifest import Intrinsics, parse_manifest
from services.core.scene import SceneDescription
from services.planner.scene_compose import (
    compose_main,
    compose_scene,
    render_preview,
    validate_scene,
)
from services.planner.sim.capture_camera import look_at, matrix_to_pose, pose_to_matrix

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


def test_compose_derives_support_under_objects_and_region():
    scene = make_scene()
    support = scene.support
    assert support.top_z == pytest.approx(0.0, abs=1e-6)
    lo = np.array(support.center_xy) - np.array(support.size_m[:2]) / 2
    hi = np.array(support.center_xy) + np.array(support.size_m[:2]) / 2
    # Objects' footprints and the region (grown by the block's footprint) are covered.
    for x, y in [(0.48, 0.12), (0.58, -0.23), (0.42, -0.07), (0.4, 0.2), (0.6, -0.2)]:
        assert lo[0] < x < hi[0] and lo[1] < y < hi[1]
    assert hi[0] - lo[0] < 0.6  # and not much more: a margin of 10 cm


def test_compose_support_top_follows_the_lowest_object_bottom():
    objects = make_manifest_dict()["objects"]
    for obj in objects:
        obj["initial_pose"]["position"][2] += 0.12
    assert make_scene(objects=objects).support.top_z == pytest.approx(0.12)


def test_compose_support_top_accounts_for_rotation():
    # A 10 x 4 x 4 cm box standing on its end: its bottom is 5 cm below its centre.
    tilt = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)
    objects = [
        {
            "name": "bar",
            "asset": "block",
            "size_m": [0.1, 0.04, 0.04],
            "initial_pose": {"position": [0.5, 0.0, 0.25], "orientation_wxyz": tilt},
        }
    ]
    assert make_scene(objects=objects).support.top_z == pytest.approx(0.20, abs=1e-6)


def test_compose_categories_colours_masses_and_regions():
    scene = make_scene(
        randomisation={
            "region": {"x": [0.4, 0.6], "y": [-0.2, 0.2]},
            "per_object": {"blue_block": {"x": [0.45, 0.55], "y": [0.0, 0.2]}},
        }
    )
    block, bowl = scene.objects
    assert (block.category, block.color) == ("block", "blue")
    assert (bowl.category, bowl.color) == ("container", "red")
    assert block.mass_kg == pytest.approx(0.045, rel=0.01)
    assert block.region is not None and block.region.x == (0.45, 0.55)
    assert bowl.region is None  # not movable
    assert scene.cameras.fixed.intrinsics.cx == 171.5
    assert scene.instruction == "put the blue block into the red bowl"
    assert scene.robot.capture_joint_positions[3] == pytest.approx(-2.356)


def test_compose_colour_from_asset_when_the_name_has_none():
    objects = [
        {
            "name": "fruit1",
            "asset": "banana",
            "size_m": [0.18, 0.05, 0.03],
            "initial_pose": {"position": [0.5, 0.0, 0.015]},
        }
    ]
    (banana,) = make_scene(objects=objects).objects
    assert (banana.category, banana.color) == ("fruit", "yellow")


def test_compose_factory_manifest_and_the_cameras_see_the_workspace():
    from tests.factories.manifest import DEMO_MANIFEST

    scene = compose_scene(parse_manifest(DEMO_MANIFEST.read_text()))
    validate_scene(scene)
    assert scene.robot.name == "xarm7"
    assert scene.support.top_z == pytest.approx(0.0)
    assert [o.category for o in scene.objects] == ["block", "container"]


# --- validation ------------------------------------------------------------------------------


def test_valid_scene_passes():
    validate_scene(make_scene())


def test_unknown_robot_is_reported():
    robot = make_manifest_dict()["robot"] | {"name": "ur5"}
    with pytest.raises(InvalidInput) as exc:
        validate_scene(make_scene(robot=robot))
    assert error_paths(exc) == ["robot.name"]


def test_unknown_asset_is_reported_with_its_path_and_the_known_names():
    scene = make_scene(objects=with_object(1, asset="teapot"))
    with pytest.raises(InvalidInput) as exc:
        validate_scene(scene)
    assert error_paths(exc) == ["objects[1].asset"]
    message = exc.value.errors[0]["message"]
    assert message.startswith("unknown asset 'teapot'; known:") and "banana" in message


def test_object_beyond_reach_is_reported():
    scene = make_scene(objects=with_object(0, initial_pose={"position": [0.5, 0.75, 0.02]}))
    with pytest.raises(InvalidInput) as exc:
        validate_scene(scene)
    assert error_paths(exc) == ["objects[0].initial_pose.position"]
    assert "reach" in exc.value.errors[0]["message"]


def test_interpenetrating_objects_are_reported():
    # The block's centre 6 cm from the bowl's: deep in the bowl's wall.
    scene = make_scene(objects=with_object(0, initial_pose={"position": [0.5, -0.09, 0.02]}))
    with pytest.raises(InvalidInput) as exc:
        validate_scene(scene)
    assert error_paths(exc) == ["objects[0].initial_pose"]
    assert "interpenetrates objects[1] (red_bowl)" in exc.value.errors[0]["message"]


def test_touching_objects_are_not_interpenetrating():
    objects = with_object(0, initial_pose={"position": [0.5, 0.0, 0.02]})
    objects[1] = {
        "name": "green_block",
        "asset": "block",
        "size_m": [0.04, 0.04, 0.04],
        "initial_pose": {"position": [0.5, 0.0405, 0.02]},
    }
    validate_scene(make_scene(objects=objects))


def test_floating_object_is_reported():
    scene = make_scene(objects=with_object(0, initial_pose={"position": [0.5, 0.1, 0.05]}))
    with pytest.raises(InvalidInput) as exc:
        validate_scene(scene)
    assert error_paths(exc) == ["objects[0].initial_pose.position"]
    assert "floats 30.0 mm above the support" in exc.value.errors[0]["message"]


def test_sinking_object_is_reported():
    scene = make_scene(
        objects=with_object(0, initial_pose={"position": [0.5, 0.1, 0.01]}),
        support={"top_z": 0.0},
    )
    with pytest.raises(InvalidInput) as exc:
        validate_scene(scene)
    assert error_paths(exc) == ["objects[0].initial_pose.position"]
    assert "sinks 10.0 mm into the support" in exc.value.errors[0]["message"]


def test_object_off_the_support_is_reported():
    scene = make_scene(support={"center_xy": (0.5, -0.35), "size_m": (0.5, 0.5, 0.05)})
    with pytest.raises(InvalidInput) as exc:
        validate_scene(scene)
    assert error_paths(exc) == ["objects[0].initial_pose.position"]
    assert "not over the support" in exc.value.errors[0]["message"]


def test_object_resting_in_the_bowl_is_valid():
    from services.planner.sim.world import World

    scene = make_scene(objects=with_object(0, initial_pose={"position": [0.5, -0.15, 0.06]}))
    with World(scene) as world:
        world.step(360)
        position, orientation = world.object_pose("blue_block")
    assert position[2] < 0.04  # it fell into the bowl, above the table
    settled = with_object(
        0,
        initial_pose={"position": position.tolist(), "orientation_wxyz": orientation.tolist()},
    )
    validate_scene(make_scene(objects=settled, support={"top_z": 0.0}))


def test_camera_looking_away_is_reported():
    cameras = make_manifest_dict()["cameras"]
    cameras["fixed"]["extrinsics"] = fixed_camera_pose(target=(2.0, 0.0, 0.3))
    with pytest.raises(InvalidInput) as exc:
        validate_scene(make_scene(cameras=cameras))
    assert error_paths(exc) == ["cameras.fixed.extrinsics"]
    assert "looks away" in exc.value.errors[0]["message"]


def test_all_problems_are_reported_at_once():
    objects = with_object(1, asset="teapot")
    objects[0]["initial_pose"] = {"position": [0.3, 0.85, 0.02]}
    cameras = make_manifest_dict()["cameras"]
    cameras["fixed"]["extrinsics"] = fixed_camera_pose(target=(0.5, 3.0, 0.0))
    with pytest.raises(InvalidInput) as exc:
        validate_scene(make_scene(objects=objects, cameras=cameras))
    assert sorted(error_paths(exc)) == [
        "cameras.fixed.extrinsics",
        "objects[0].initial_pose.position",  # beyond reach
        "objects[1].asset",
    ]


# --- preview -----------------------------------------------------------------------------------


def test_preview_uses_the_exact_camera_model(tmp_path):
    from services.planner.sim.capture_camera import project_points

    scene = make_scene()
    png = render_preview(scene, tmp_path / "preview.png")
    image = np.asarray(Image.open(png).convert("RGB")).astype(int)
    intr: Intrinsics = scene.cameras.fixed.intrinsics
    assert image.shape == (intr.height, intr.width, 3)
    camera = pose_to_matrix(scene.cameras.fixed.extrinsics)
    # The top face centre of the blue block lands on blue pixels; 2.5 cm beside the block
    # (on the table) the colour is not blue.
    (u, v), (u_off, v_off) = project_points([[0.5, 0.1, 0.04], [0.5, 0.145, 0.0]], intr, camera)
    r, g, b = image[round(v), round(u)]
    assert b > r + 60 and b > g + 40
    r, g, b = image[round(v_off), round(u_off)]
    assert not (b > r + 60 and b > g + 40)


def test_compose_main_writes_scene_and_preview(tmp_path):
    manifest_path = tmp_path / "manifest.json"
    manifest_path.write_text(json.dumps(make_manifest_dict()))
    scene_path, preview_path = compose_main(manifest_path, tmp_path / "out")
    scene = SceneDescription.model_validate_json(scene_path.read_text())
    assert scene == make_scene()
    assert Image.open(preview_path).size == (320, 240)


def test_compose_main_refuses_an_invalid_manifest_scene(tmp_path):
    manifest_path = tmp_path / "manifest.json"
    manifest_path.write_text(json.dumps(make_manifest_dict(objects=with_object(0, asset="x"))))
    with pytest.raises(InvalidInput) as exc:
        compose_main(manifest_path, tmp_path / "out")
    assert error_paths(exc) == ["objects[0].asset"]
    assert not (tmp_path / "out" / "scene.json").exists()


def test_compose_main_resolves_mesh_paths_next_to_the_manifest(tmp_path):
    import trimesh

    trimesh.creation.box(extents=(30.0, 30.0, 30.0)).export(tmp_path / "crate.obj")  # mm
    objects = with_object(0, asset="crate.obj", size_m=[0.03, 0.03, 0.03])
    objects[0]["initial_pose"] = {"position": [0.5, 0.1, 0.015]}
    manifest_path = tmp_path / "manifest.json"
    manifest_path.write_text(json.dumps(make_manifest_dict(objects=objects)))
    scene_path, _ = compose_main(manifest_path, tmp_path / "out")
    scene = SceneDescription.model_validate_json(scene_path.read_text())
    assert scene.objects[0].asset == str(tmp_path / "crate.obj")


@pytest.mark.parametrize("example", ["block_into_bowl", "fruit_packing"])
def test_shipped_examples_validate(example):
    root = Path(__file__).resolve().parents[3] / "examples" / example
    manifest = parse_manifest((root / "manifest.json").read_text())
    validate_scene(compose_scene(manifest))
    shipped = SceneDescription.model_validate_json((root / "scene.json").read_text())
    validate_scene(shipped)
    assert [o.name for o in shipped.objects] == [o.name for o in manifest.objects]
