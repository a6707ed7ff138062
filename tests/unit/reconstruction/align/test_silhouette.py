"""The silhouette term pins a robot whose SfM points are few and noisy."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.geometry import sim3_error
from services.reconstruction.align.appearance import (
    align_by_robot_appearance,
)
from services.reconstruction.align.observations import (
    projected_robot_masks,
)
from services.reconstruction.align.silhouette import silhouette_refine
from tests.unit.reconstruction.align.conftest import (
    ROBOT_FROM_SFM,
    make_observations,
    make_robot_surface,
    perturbed,
)

pytest.importorskip("open3d")


def test_the_silhouette_term_pins_a_robot_whose_points_are_few_and_noisy():
    rng = np.random.default_rng(7)
    surface = make_robot_surface()
    observations, _ = make_observations(surface, rng)
    # A plain arm: 60 SfM points, 4 mm of noise; masks from a (here: perfect) segmentation.
    noisy = surface.sample(60, rng) + rng.normal(scale=0.004, size=(60, 3))
    points = ROBOT_FROM_SFM.inverse().apply(noisy)
    start = perturbed(ROBOT_FROM_SFM, mm=8.0, deg=1.5, percent=1.5)
    masks = projected_robot_masks(surface, ROBOT_FROM_SFM, 0.0)
    refined, info = silhouette_refine(observations, surface, masks, start, points)
    before, after = sim3_error(start, ROBOT_FROM_SFM), sim3_error(refined, ROBOT_FROM_SFM)
    assert info["iou_end"] > info["iou_start"] and info["cost_end"] < info["cost_start"]
    # 160x120 test cameras: a pixel is about 9 mm at the arm, so only the relative gain is
    # checked here (on a real 640x480 capture the term reaches 0.35 mm, see RobotAlignParams).
    assert after.translation_mm < 0.6 * before.translation_mm, (after.to_dict(), info)
    assert after.rotation_deg < 0.5 * before.rotation_deg, after.to_dict()
    assert after.scale_error_percent < 0.3 * before.scale_error_percent, after.to_dict()
    # The default masks (the model projected with the estimate) never run the term.
    result = align_by_robot_appearance(observations, surface, initial=start)
    assert not any("silhouette" in r for r in result.rounds)
