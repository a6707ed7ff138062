"""Projected robot masks and multi-view voting separate robot points from floor points and
outvote single-view leakage."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from services.reconstruction.align.observations import (
    CameraView,
    ModelObservations,
    projected_robot_masks,
    vote_robot_points,
)
from tests.unit.reconstruction.align.conftest import (
    ROBOT_FROM_SFM,
    make_observations,
    make_robot_surface,
    perturbed,
)

pytest.importorskip("open3d")


def test_projected_masks_and_voting_separate_robot_from_floor_points():
    rng = np.random.default_rng(2)
    surface = make_robot_surface()
    observations, is_robot = make_observations(surface, rng)
    estimate = perturbed(ROBOT_FROM_SFM, mm=5.0, deg=0.5, percent=0.5)
    vote = vote_robot_points(observations, projected_robot_masks(surface, estimate, 4.0))
    found = vote.is_robot
    precision = (found & is_robot).sum() / found.sum()
    recall = (found & is_robot).sum() / (is_robot & (vote.total >= 3)).sum()
    assert precision > 0.95 and recall > 0.95, (precision, recall)


def test_voting_outvotes_single_view_leakage():
    views = tuple(
        CameraView(k, f"v{k}", SimpleNamespace(width=10, height=10), np.eye(4), 1) for k in range(4)
    )
    # Point 0 is inside the mask in 3 of 4 views, point 1 in 1 of 4, point 2 has 2 views.
    observations = ModelObservations(
        views=views,
        point_ids=np.arange(3),
        xyz=np.zeros((3, 3)),
        obs_point=np.array([0, 0, 0, 0, 1, 1, 1, 1, 2, 2]),
        obs_view=np.array([0, 1, 2, 3, 0, 1, 2, 3, 0, 1]),
        obs_xy=np.array(
            [[2.5, 2.5]] * 3 + [[8.5, 8.5]] + [[2.5, 2.5]] + [[8.5, 8.5]] * 3 + [[2.5, 2.5]] * 2
        ),
    )

    def masks(view):
        mask = np.zeros((10, 10), bool)
        mask[:5, :5] = True
        return mask

    vote = vote_robot_points(observations, masks, vote_ratio=0.5, min_track_length=3)
    assert vote.is_robot.tolist() == [True, False, False]
    assert vote.inside.tolist() == [3, 1, 2]
