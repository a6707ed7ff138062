"""Deployment-camera anchoring: the reprojection refinement on simulated stills, 2D-3D
descriptor matching (global and guided by a pose), and the wrist camera's pose against the
capture's pybullet FK."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.geometry import sim3_error, sim3_from_camera_pairs
from services.reconstruction.align.anchor import (
    AnchorParams,
    ModelFeatureIndex,
    refine_sim3_on_reprojection,
    wrist_camera_pose,
)
from services.robots import get_robot
from tests.unit.reconstruction.align.conftest import (
    ROBOT_FROM_SFM,
    look_at,
    make_manifest,
    simulated_still,
)

pytest.importorskip("open3d")


def test_anchoring_refinement_beats_the_closed_form_on_simulated_stills():
    rng = np.random.default_rng(5)
    world = np.c_[rng.uniform(0.0, 0.8, 400), rng.uniform(-0.4, 0.4, 400), rng.uniform(0, 0.3, 400)]
    fixed = look_at(np.array([1.15, 0.0, 0.65]), (0.4, 0.0, 0.05))
    wrist = look_at(np.array([0.45, 0.05, 0.45]), (0.45, 0.0, 0.0))
    stills = [
        simulated_still("fixed", fixed, world, rng),
        simulated_still("wrist", wrist, world, rng),
    ]
    closed = sim3_from_camera_pairs(
        np.stack([s.sfm_from_camera for s in stills]),
        np.stack([s.robot_base_from_camera for s in stills]),
    )
    refined = refine_sim3_on_reprojection(closed, stills)
    closed_error = sim3_error(closed, ROBOT_FROM_SFM)
    error = sim3_error(refined, ROBOT_FROM_SFM)
    assert closed_error.translation_mm > 1.0  # the PnP noise shows in the closed form
    assert error.translation_mm < 0.5 and error.rotation_deg < 0.05
    assert error.scale_error_percent < 0.1


def test_descriptor_matching_keeps_distinct_points_and_drops_ambiguous_ones():
    rng = np.random.default_rng(6)
    points = rng.normal(size=(50, 128)).astype(np.float32)
    points[1] = points[0] + 0.01 * rng.normal(size=128)  # two look-alike points
    # Each point observed twice (slightly different views).
    observed = np.repeat(points, 2, axis=0) + 0.05 * rng.normal(size=(100, 128))
    owner = np.repeat(np.arange(50), 2)
    index = ModelFeatureIndex(
        descriptors=(observed / np.linalg.norm(observed, axis=1, keepdims=True)).astype(np.float32),
        starts=np.arange(0, 100, 2),
        point_ids=np.arange(50) + 1000,
        xyz=rng.normal(size=(50, 3)),
    )
    assert np.array_equal(owner[index.starts], np.arange(50))
    queries = points[[0, 5, 7, 9]] + 0.05 * rng.normal(size=(4, 128))
    distractor = rng.normal(size=(1, 128))
    rows, cols = index.match(np.vstack([queries, distractor]), max_ratio=0.8, max_distance=0.7)
    matched = dict(zip(rows.tolist(), cols.tolist(), strict=True))
    assert matched == {1: 5, 2: 7, 3: 9}  # the look-alike and the distractor are dropped


def test_guided_matching_tells_the_copies_of_a_repeated_brick_apart():
    # A brick wall: 10 x 10 bricks, each corner showing one of only 4 looks, so the global
    # ratio test drops every match; a pose (here the true one, as the few right matches of a
    # repetitive still give it) lets each keypoint pick the copy it sees.
    rng = np.random.default_rng(7)
    looks = rng.normal(size=(4, 128)).astype(np.float32)
    grid = np.stack(np.meshgrid(np.arange(10), np.arange(10), indexing="ij"), -1).reshape(-1, 2)
    xyz = np.c_[0.1 * grid - 0.45, np.full(100, 2.0)]  # a wall 2 m in front of the camera
    look_of = (grid[:, 0] % 2) * 2 + grid[:, 1] % 2
    observed = looks[look_of] + 0.02 * rng.normal(size=(100, 128))
    index = ModelFeatureIndex(
        descriptors=(observed / np.linalg.norm(observed, axis=1, keepdims=True)).astype(np.float32),
        starts=np.arange(100),
        point_ids=np.arange(100),
        xyz=xyz,
    )
    cam_params = (400.0, 400.0, 320.0, 240.0)
    cam_from_sfm = np.eye(4)
    uv = np.c_[400.0 * xyz[:, 0] / 2.0 + 320.0, 400.0 * xyz[:, 1] / 2.0 + 240.0]
    keypoints = uv + rng.normal(scale=0.5, size=uv.shape)
    queries = looks[look_of] + 0.05 * rng.normal(size=(100, 128))
    rows, _ = index.match(queries, max_ratio=0.8, max_distance=0.7)
    assert len(rows) == 0  # every corner has look-alikes
    rows, cols = index.guided_match(
        keypoints, queries, cam_from_sfm, cam_params, (640, 480), radius_px=12.0, max_distance=0.7
    )
    assert len(rows) == 100 and np.array_equal(cols, rows)  # every keypoint, its own brick
    # A pose two bricks off (the next copy of the same look) matches keypoints to that copy,
    # which is why the anchoring gates (camera residuals, the cross-check) still judge it.
    shifted = np.eye(4)
    shifted[0, 3] = 0.2
    rows, cols = index.guided_match(
        keypoints, queries, shifted, cam_params, (640, 480), radius_px=12.0, max_distance=0.7
    )
    assert len(rows) > 0 and not np.any(cols == rows)
    # Off by default (see AnchorParams.guided_rounds); a chance pose may not seed it.
    assert AnchorParams().guided_rounds == 0
    with pytest.raises(ValueError, match="guided_min_inliers"):
        AnchorParams(guided_min_inliers=3)


@pytest.mark.parametrize(
    ("robot", "joints"),
    [
        ("panda", [0.1, -0.6, 0.2, -2.2, 0.1, 1.7, 0.7]),
        ("xarm7", [0.2, 0.1, -0.1, 1.1, 0.1, 1.2, 0.3]),
    ],
)
def test_wrist_camera_pose_matches_the_captures_pybullet_fk(robot, joints):
    pytest.importorskip("pybullet")
    from services.core.geometry import pose_matrix
    from services.synthetic.world import _posed_visuals

    manifest = make_manifest(robot, joints)
    base = pose_matrix(manifest.robot.base_pose.position, (1, 0, 0, 0))
    # The capture renders the wrist still from pybullet's FK of the same link (ground truth).
    base_from_link, _ = _posed_visuals(get_robot(robot), joints, base, meshes=False)
    hand_eye = manifest.cameras.wrist.hand_eye
    expected = base_from_link @ pose_matrix(hand_eye.position, hand_eye.orientation_wxyz)
    np.testing.assert_allclose(wrist_camera_pose(manifest), expected, atol=1e-6)


def test_a_lower_peak_threshold_finds_more_still_features_in_weak_texture():
    pytest.importorskip("pycolmap")
    from scipy import ndimage

    from services.reconstruction.align.anchor import extract_still_features

    rng = np.random.default_rng(1)
    base = ndimage.gaussian_filter(rng.normal(size=(120, 160)), 2.0)
    still = np.clip(128 + 6 * base / base.std(), 0, 255).astype(np.uint8)
    default, _ = extract_still_features(still, AnchorParams(num_threads=1))
    lower, descriptors = extract_still_features(
        still, AnchorParams(num_threads=1, sift_peak_threshold=0.002)
    )
    assert len(lower) > 1.5 * max(len(default), 1) and descriptors.shape == (len(lower), 128)
    with pytest.raises(ValueError, match="sift_peak_threshold"):
        AnchorParams(sift_peak_threshold=0.0)
