"""Camera: OpenCV axes, integer pixel centres, projection, resizing and validation."""

from __future__ import annotations

import numpy as np
import pytest

from services.renderer import Camera


def test_projection_follows_the_pinhole_formula_with_opencv_axes():
    cam = Camera(fx=100.0, fy=120.0, cx=31.5, cy=23.5, width=64, height=48)
    uv, z = cam.project(np.array([[0.0, 0.0, 2.0], [0.2, -0.1, 1.0], [0.0, 0.0, -1.0]]))
    np.testing.assert_allclose(uv[0], [31.5, 23.5])
    np.testing.assert_allclose(uv[1], [100.0 * 0.2 + 31.5, 120.0 * -0.1 + 23.5])
    np.testing.assert_allclose(z[:2], [2.0, 1.0])
    assert np.isnan(uv[2]).all()


def test_look_at_points_z_at_the_target_and_poses_invert():
    cam = Camera.look_at(
        (1.0, 2.0, 3.0), (1.0, 2.0, 5.0), up=(0, -1, 0), width=40, height=30, fx=50
    )
    uv, z = cam.project(np.array([[1.0, 2.0, 5.0], [1.5, 2.0, 5.0]]))
    np.testing.assert_allclose(uv[0], [19.5, 14.5])
    assert z[0] == pytest.approx(2.0)
    assert uv[1, 0] > uv[0, 0]  # +x world is image-right for this pose (x right, y down)
    np.testing.assert_allclose(cam.camera_from_world @ cam.world_from_camera, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(cam.position, [1.0, 2.0, 3.0])


def test_scaled_keeps_the_field_of_view():
    cam = Camera(fx=100.0, fy=100.0, cx=63.5, cy=47.5, width=128, height=96)
    half = cam.scaled(64, 48)
    assert (half.fx, half.cx, half.cy) == (50.0, 31.5, 23.5)
    point = np.array([[0.3, -0.2, 2.0]])
    uv_full, _ = cam.project(point)
    uv_half, _ = half.project(point)
    np.testing.assert_allclose((uv_half + 0.5) * 2.0, uv_full + 0.5)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"fx": -1.0}, "fx"),
        ({"width": 0}, "width"),
        ({"height": 2.5}, "height"),
        ({"world_from_camera": np.diag([1.0, 1.0, -1.0, 1.0])}, "proper rotation"),
        ({"world_from_camera": np.eye(3)}, "4x4"),
    ],
)
def test_invalid_cameras_raise(kwargs, message):
    args = {"fx": 50.0, "fy": 50.0, "cx": 10.0, "cy": 10.0, "width": 20, "height": 20}
    with pytest.raises(ValueError, match=message):
        Camera(**{**args, **kwargs})
