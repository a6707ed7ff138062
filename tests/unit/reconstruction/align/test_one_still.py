"""One still registers and the other does not (issue 16 item 4): the registered still fixes the
pose but the scale, the robot the scale; the failed still is named with its own numbers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from services.core.geometry import sim3_error
from services.core.manifest import Intrinsics
from services.reconstruction.align.anchor import (
    DeploymentStill,
    ModelFeatureIndex,
    register_still,
)
from services.reconstruction.align.appearance import fit_scale_about_still
from services.reconstruction.align.gates import (
    QualityGates,
    check_reconstruction_gates,
    failed_gates,
)
from services.reconstruction.align.grabcut_masks import refine_scale_on_image_masks
from tests.unit.reconstruction.align.conftest import (
    ROBOT_FROM_SFM,
    look_at,
    make_observations,
    make_robot_surface,
)
from tests.unit.reconstruction.align.test_grabcut_masks import FAST, film, plain_arm

pytest.importorskip("open3d")


def test_one_still_fixes_the_pose_and_the_robots_outline_the_scale(tmp_path: Path):
    rng = np.random.default_rng(11)
    surface = make_robot_surface()
    observations, is_robot = make_observations(surface, rng, size=(320, 240))
    frames = film(observations, surface, tmp_path, rng)
    # A plain arm: 60 robot points with 6 mm of noise.
    model = plain_arm(observations, is_robot, rng, keep=60, noise_m=0.006)
    robot_from_cam = look_at(np.array([1.2, 0.1, 0.7]), (0.2, 0.0, 0.25))
    sfm_from_cam = ROBOT_FROM_SFM.inverse().apply_to_pose(robot_from_cam)
    start_scale = ROBOT_FROM_SFM.scale * 1.03  # the scale hypotheses' best guess, 3 % off
    points = fit_scale_about_still(sfm_from_cam, robot_from_cam, start_scale, model, surface)
    assert points.success and points.initial_source == "one_still", points.reason
    by_points = sim3_error(points.robot_base_from_sfm, ROBOT_FROM_SFM)
    # Rotation comes from the still (exact here): only the scale was fitted, from few noisy
    # points (measured 0.41 %, 5.7 mm: outside the bound, as on a real plain arm).
    assert by_points.rotation_deg < 1e-6 and by_points.scale_error_percent < 3.0
    refined = refine_scale_on_image_masks(
        model, surface, points, sfm_from_cam, robot_from_cam, frames, FAST
    )
    error = sim3_error(refined.robot_base_from_sfm, ROBOT_FROM_SFM)
    assert error.rotation_deg < 1e-6
    assert error.scale_error_percent < by_points.scale_error_percent, error.to_dict()
    gates = check_reconstruction_gates(QualityGates(), robot=refined, robot_is_final=True)
    if not failed_gates(gates):  # accepted: within the bound
        assert error.translation_mm <= 5.0 and error.scale_error_percent <= 0.5, error.to_dict()
    assert refined.mask_agreement_iou > 0.85 and refined.spread["rotation_deg"] < 1e-6


def test_a_featureless_still_is_named_with_its_own_numbers_and_what_to_do(tmp_path: Path):
    pytest.importorskip("pycolmap")
    blank = tmp_path / "wrist.png"
    Image.fromarray(np.full((240, 320), 128, dtype=np.uint8)).save(blank)
    still = DeploymentStill(
        "wrist", blank, Intrinsics(fx=300, fy=300, cx=160, cy=120, width=320, height=240), np.eye(4)
    )
    empty = ModelFeatureIndex(
        np.zeros((0, 128), np.float32),
        np.zeros(0, np.int64),
        np.zeros(0, np.int64),
        np.zeros((0, 3)),
    )
    registration = register_still(still, empty)
    assert not registration.success and registration.status == "no_features"
    assert registration.reason.startswith("wrist still: only 0 SIFT features, need 25")
    assert "take it where the camera sees textured scene" in registration.reason
