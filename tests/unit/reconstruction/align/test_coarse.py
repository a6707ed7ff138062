"""FPFH + RANSAC candidates, ranked after ICP, find the robot without an initial estimate."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.geometry import sim3_error
from services.reconstruction.align.coarse import coarse_register_fpfh, select_coarse_candidate
from tests.unit.reconstruction.align.conftest import ROBOT_FROM_SFM, make_robot_surface

pytest.importorskip("open3d")


def test_fpfh_candidates_ranked_after_icp_find_the_robot_without_an_initial_estimate():
    rng = np.random.default_rng(1)
    surface = make_robot_surface()
    # A partial, noisy view: only the points a camera in front (+x, +z side) would see.
    points = surface.sample(4000, rng)
    visible = points[(points[:, 0] > -0.03) & (points[:, 1] < 0.05)][:700]
    source = ROBOT_FROM_SFM.inverse().apply(visible + rng.normal(scale=0.001, size=visible.shape))
    reference = surface.sample(8000, rng)
    candidates = coarse_register_fpfh(
        source, reference, voxels=(0.02,), scale_hypotheses=(0.9, 1.0, 1.1), seeds=(0,)
    )
    assert candidates
    chosen, icp, score = select_coarse_candidate(source, surface, candidates, trim_fraction=0.6)
    assert chosen is not None and score > 0.8
    error = sim3_error(icp.sim3, ROBOT_FROM_SFM)
    assert error.translation_mm < 2.0 and error.rotation_deg < 0.3
    assert error.scale_error_percent < 0.3
