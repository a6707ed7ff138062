"""Scaled trimmed ICP recovers a similarity despite outliers."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.geometry import sim3_error
from services.reconstruction.align.icp import scaled_icp
from tests.unit.reconstruction.align.conftest import ROBOT_FROM_SFM, make_robot_surface, perturbed

pytest.importorskip("open3d")


def test_scaled_icp_recovers_the_similarity_despite_outliers():
    rng = np.random.default_rng(0)
    surface = make_robot_surface()
    on_robot = surface.sample(600, rng) + rng.normal(scale=0.001, size=(600, 3))
    outliers = rng.uniform([-0.2, -0.2, 0.0], [0.6, 0.2, 0.7], size=(90, 3))
    source = ROBOT_FROM_SFM.inverse().apply(np.concatenate([on_robot, outliers]))
    start = perturbed(ROBOT_FROM_SFM, mm=15.0, deg=3.0, percent=3.0)
    result = scaled_icp(source, surface.closest_points, start, trim_fraction=0.6)
    error = sim3_error(result.sim3, ROBOT_FROM_SFM)
    assert result.converged
    assert error.translation_mm < 1.0 and error.rotation_deg < 0.2
    assert error.scale_error_percent < 0.2
    assert result.residual_rms < 0.0015
