"""Unit tests of scene composition and validation (services/scene/): the derived support,
categories, colours and regions; one test per validation error with its JSON path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.core.errors import InvalidInput
from services.core.manifest import parse_manifest
from services.core.scene import SceneDescription
from services.scene import compose_scene, validate_scene
from tests.factories.paths import EXAMPLES
from tests.factories.scene import (
    error_paths,
    fixed_camera_pose,
    make_manifest_dict,
    make_scene,
    with_object,
)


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


@pytest.mark.parametrize("example", ["block_into_bowl", "fruit_packing"])
def test_shipped_examples_validate(example):
    root = EXAMPLES / example
    manifest = parse_manifest((root / "manifest.json").read_text())
    validate_scene(compose_scene(manifest))
    shipped = SceneDescription.model_validate_json((root / "scene.json").read_text())
    validate_scene(shipped)
    assert [o.name for o in shipped.objects] == [o.name for o in manifest.objects]
