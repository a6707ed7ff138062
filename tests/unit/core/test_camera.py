"""Unit tests of services/core/camera.py: manifest Poses <-> matrices, look-at, K and
projection, and the pybullet (OpenGL) view matrix, on seeded random cameras."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.core.camera import (
    camera_matrix,
    gl_projection,
    gl_view,
    look_at,
    matrix_to_pose,
    pose_to_matrix,
    project_points,
)
from services.core.geometry import pose_matrix
from services.core.manifest import Intrinsics, Pose

INTRINSICS = Intrinsics(width=640, height=480, fx=500.0, fy=510.0, cx=319.5, cy=239.5)


def test_pose_round_trips_through_its_matrix_with_w_non_negative():
    rng = np.random.default_rng(0)
    for r in Rotation.random(20, random_state=rng):
        m = np.eye(4)
        m[:3, :3] = r.as_matrix()
        m[:3, 3] = rng.uniform(-1, 1, 3)
        pose = matrix_to_pose(m)
        assert pose.orientation_wxyz[0] >= 0
        np.testing.assert_allclose(pose_to_matrix(pose), m, atol=1e-6)


def test_pose_to_matrix_keeps_scipys_rounding():
    pose = Pose(position=(0.1, 0.2, 0.3), orientation_wxyz=(0.988771, 0.0, 0.0, 0.149438))
    expected = pose_matrix(pose.position, pose.orientation_wxyz, rounding="scipy")
    np.testing.assert_array_equal(pose_to_matrix(pose), expected)


def test_look_at_points_the_optical_axis_at_the_target_with_image_up_towards_up():
    rng = np.random.default_rng(1)
    for _ in range(20):
        eye, target = rng.uniform(-2, 2, 3), rng.uniform(-0.2, 0.2, 3)
        pose = look_at(eye, target)
        r = pose[:3, :3]
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_array_equal(pose[:3, 3], eye)
        forward = (target - eye) / np.linalg.norm(target - eye)
        np.testing.assert_allclose(r[:, 2], forward, atol=1e-12)
        assert r[:, 1] @ np.array([0.0, 0.0, 1.0]) <= 1e-12  # image y (down) points away from up
        uv = project_points(target, INTRINSICS, pose)[0]
        np.testing.assert_allclose(uv, (INTRINSICS.cx, INTRINSICS.cy), atol=1e-9)


def test_look_at_straight_down_and_rolled():
    down = look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    np.testing.assert_allclose(down[:3, 2], (0.0, 0.0, -1.0), atol=1e-12)
    rolled = look_at((1.0, 0.0, 0.5), (0.0, 0.0, 0.0), roll_rad=0.3)
    plain = look_at((1.0, 0.0, 0.5), (0.0, 0.0, 0.0))
    np.testing.assert_allclose(rolled[:3, 2], plain[:3, 2], atol=1e-12)
    angle = math.acos(np.clip(rolled[:3, 0] @ plain[:3, 0], -1, 1))
    assert angle == pytest.approx(0.3)


def test_camera_matrix_and_projection():
    k = camera_matrix(INTRINSICS)
    np.testing.assert_array_equal(k, [[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])
    camera = np.eye(4)  # camera at the origin looking down +z
    uv = project_points([[0.1, -0.2, 2.0], [0.0, 0.0, -1.0]], INTRINSICS, camera)
    np.testing.assert_allclose(uv[0], (319.5 + 500 * 0.05, 239.5 - 510 * 0.1))
    assert np.isnan(uv[1]).all()  # behind the camera


def test_gl_matrices_are_column_major_and_map_the_camera_axes():
    pose = look_at((1.0, 0.5, 0.8), (0.0, 0.0, 0.0))
    view = np.array(gl_view(pose)).reshape(4, 4).T
    target_in_gl = view @ np.array([0.0, 0.0, 0.0, 1.0])
    # OpenGL cameras look down -z: the target is in front at -distance.
    assert target_in_gl[2] == pytest.approx(-np.linalg.norm([1.0, 0.5, 0.8]))
    np.testing.assert_allclose(target_in_gl[:2], 0.0, atol=1e-12)
    proj = np.array(gl_projection(INTRINSICS, near=0.1, far=10.0)).reshape(4, 4).T
    for z in (0.1, 10.0):  # near and far planes land on NDC depth -1 and +1
        clip = proj @ np.array([0.0, 0.0, -z, 1.0])
        assert clip[2] / clip[3] == pytest.approx(-1.0 if z == 0.1 else 1.0)
