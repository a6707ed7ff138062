"""The no-stills pose search finds the robot standing on the support, and says why when
nothing stands there."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.core.geometry import sim3_error
from services.reconstruction.align.observations import (
    ModelObservations,
)
from services.reconstruction.align.pose_search import PoseSearchParams, search_robot_pose
from tests.unit.reconstruction.align.conftest import (
    ROBOT_FROM_SFM,
    make_observations,
    make_robot_surface,
)

pytest.importorskip("open3d")


def test_the_pose_search_finds_the_robot_standing_on_the_floor_without_any_estimate():
    rng = np.random.default_rng(5)
    surface = make_robot_surface()
    observations, _ = make_observations(surface, rng)
    found, info = search_robot_pose(observations, surface, support_z_m=0.0)
    assert found is not None, info
    error = sim3_error(found, ROBOT_FROM_SFM)
    assert error.translation_mm < 2.0 and error.rotation_deg < 0.3, (error.to_dict(), info)
    assert error.scale_error_percent < 0.3
    assert info["cluster_points"] >= 400 and info["hypotheses"] == 36 * 7
    # Every shortlisted yaw was refined and scored by free-space consistency.
    assert len(info["shortlist"]) == 36
    assert max(s["score"] for s in info["shortlist"]) > 0


def test_the_pose_search_says_why_when_nothing_stands_on_the_support():
    rng = np.random.default_rng(6)
    surface = make_robot_surface()
    observations, is_robot = make_observations(surface, rng)
    keep = np.flatnonzero(~is_robot)
    floor_only = ModelObservations(
        views=observations.views,
        point_ids=observations.point_ids[keep],
        xyz=observations.xyz[keep],
        obs_point=np.zeros(0, dtype=np.int64),
        obs_view=np.zeros(0, dtype=np.int64),
        obs_xy=np.zeros((0, 2)),
    )
    found, info = search_robot_pose(floor_only, surface, support_z_m=0.0)
    assert found is None
    assert "stand above the support plane" in info["reason"]
    assert "out of view" in info["reason"]
    with pytest.raises(ValueError):
        PoseSearchParams(yaw_steps=2)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def test_with_no_level_plane_the_robot_is_stood_on_the_level_the_cameras_were_held_to():
    # A textureless table: the floor gives no points, a wall behind the robot is the only
    # plane. The wall is not level to the cameras; the search stands the robot on the level
    # of the cameras' x axes and the bottom of the biggest cluster instead.
    rng = np.random.default_rng(8)
    surface = make_robot_surface()
    observations, is_robot = make_observations(surface, rng)
    wall = np.c_[np.full(400, -0.7), rng.uniform(-0.7, 0.7, 400), rng.uniform(0.0, 0.8, 400)]
    walled = ModelObservations(
        views=observations.views,
        point_ids=np.arange(int(is_robot.sum()) + len(wall)),
        xyz=np.concatenate([observations.xyz[is_robot], ROBOT_FROM_SFM.inverse().apply(wall)]),
        obs_point=np.zeros(0, dtype=np.int64),
        obs_view=np.zeros(0, dtype=np.int64),
        obs_xy=np.zeros((0, 2)),
    )
    found, info = search_robot_pose(walled, surface, support_z_m=0.0)
    assert info["support"] == "cameras", info
    assert info["support_candidates"][0]["points"] >= 300  # the wall, passed over
    assert info["support_candidates"][0]["upright"] < 0.5
    assert info["camera_level"]["roll_deg"] < 0.5 and info["camera_level"]["determined"]
    assert found is not None, info
    error = sim3_error(found, ROBOT_FROM_SFM)
    assert error.translation_mm < 3.0 and error.rotation_deg < 0.3, (error.to_dict(), info)
    assert error.scale_error_percent < 0.3


def _rolled(sfm_from_camera: np.ndarray, roll: float) -> np.ndarray:
    """The camera pose turned by `roll` (radians) about its optical axis."""
    pose = sfm_from_camera.copy()
    pose[:3, :3] = pose[:3, :3] @ _rotation(np.array([0.0, 0.0, 1.0]), roll)
    return pose


def test_a_plane_the_cameras_are_not_held_upright_above_is_not_taken_for_the_support():
    # The whole scene turned a quarter turn about a horizontal axis under the same cameras:
    # its floor stands like a wall to them and is passed over.
    rng = np.random.default_rng(7)
    surface = make_robot_surface()
    observations, _ = make_observations(surface, rng)
    centre = observations.xyz.mean(axis=0)
    ups = np.array([-v.sfm_from_camera[:3, 1] for v in observations.views]).mean(axis=0)
    axis = np.cross(ups, [1.0, 0.0, 0.0] if abs(ups[0]) < 0.9 else [0.0, 1.0, 0.0])
    quarter = _rotation(axis, np.pi / 2)
    turned = ModelObservations(
        views=observations.views,
        point_ids=observations.point_ids,
        xyz=(observations.xyz - centre) @ quarter.T + centre,
        obs_point=observations.obs_point,
        obs_view=observations.obs_view,
        obs_xy=observations.obs_xy,
    )
    _, info = search_robot_pose(turned, surface, support_z_m=0.0)
    assert info["support"] == "cameras", info["support_candidates"]
    assert all(c["upright"] < 0.5 for c in info["support_candidates"])
    # The same scene upright: its floor is level to the cameras and taken for the support.
    _, upright = search_robot_pose(observations, surface, support_z_m=0.0)
    assert upright["support"] == "plane"
    assert upright["support_candidates"][0]["upright"] > 0.999
    # Cameras rolled 20 degrees either way give no level either: refused, naming the planes
    # seen, the roll and what to film.
    rolled = tuple(
        dataclasses.replace(
            v,
            sfm_from_camera=_rolled(v.sfm_from_camera, roll),
        )
        for v, roll in zip(turned.views, np.radians([20, -20] * 4), strict=True)
    )
    found, info = search_robot_pose(dataclasses.replace(turned, views=rolled), surface, 0.0)
    assert found is None
    assert "no level support" in info["reason"] and "rolled" in info["reason"], info
    assert "textured mat" in info["reason"] and "stills" in info["reason"]
