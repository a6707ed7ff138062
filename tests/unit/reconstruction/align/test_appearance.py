"""The robot-appearance method on an L-shaped stand-in robot: from a rough estimate, infeasible
without estimate or masks, and the one-still start that recovers the scale."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.geometry import Sim3, sim3_error
from services.reconstruction.align.appearance import (
    align_by_robot_appearance,
    initial_from_one_still,
)
from services.reconstruction.align.observations import (
    count_seen_through,
)
from services.reconstruction.align.params import RobotAlignParams
from tests.unit.reconstruction.align.conftest import (
    ROBOT_FROM_SFM,
    look_at,
    make_observations,
    make_robot_surface,
    perturbed,
)

pytest.importorskip("open3d")


def test_robot_appearance_recovers_the_similarity_from_a_rough_estimate():
    rng = np.random.default_rng(3)
    surface = make_robot_surface()
    observations, _ = make_observations(surface, rng)
    start = perturbed(ROBOT_FROM_SFM, mm=8.0, deg=1.0, percent=1.0)
    result = align_by_robot_appearance(observations, surface, initial=start)
    assert result.success, result.reason
    error = sim3_error(result.robot_base_from_sfm, ROBOT_FROM_SFM)
    assert error.translation_mm < 0.5 and error.rotation_deg < 0.05
    assert error.scale_error_percent < 0.05
    assert result.inlier_ratio > 0.95 and result.robot_points > 300
    assert len(result.rounds) == 2


def test_robot_appearance_without_estimate_or_masks_is_infeasible_not_an_error():
    rng = np.random.default_rng(4)
    surface = make_robot_surface()
    observations, _ = make_observations(surface, rng)
    result = align_by_robot_appearance(observations, surface)
    assert not result.success and result.status == "no_initial_estimate"
    nothing = perturbed(ROBOT_FROM_SFM, mm=0, deg=0, percent=0).compose(
        Sim3(1.0, np.eye(3), [50.0, 0.0, 0.0])  # the robot far outside every view
    )
    result = align_by_robot_appearance(observations, surface, initial=nothing)
    assert result.status == "too_few_robot_points"
    assert "on the robot" in result.reason
    with pytest.raises(ValueError):
        RobotAlignParams(vote_ratio=0.0)


def test_one_still_fixes_all_but_the_scale_and_the_robot_recovers_it():
    rng = np.random.default_rng(7)
    surface = make_robot_surface()
    observations, _ = make_observations(surface, rng)
    robot_from_cam = look_at(np.array([1.2, 0.1, 0.7]), (0.2, 0.0, 0.25))
    sfm_from_cam = ROBOT_FROM_SFM.inverse().apply_to_pose(robot_from_cam)
    estimate, info = initial_from_one_still(sfm_from_cam, robot_from_cam, observations, surface)
    assert estimate is not None, info
    error = sim3_error(estimate, ROBOT_FROM_SFM)
    assert error.translation_mm < 1.0 and error.scale_error_percent < 0.1
    # The winning hypothesis sees (almost) nothing through the robot; a shrunk scene does.
    assert count_seen_through(observations, surface, ROBOT_FROM_SFM) < 10
    shrunk = Sim3(0.5, np.eye(3), np.zeros(3)).compose(ROBOT_FROM_SFM)
    assert count_seen_through(observations, surface, shrunk) > 100
