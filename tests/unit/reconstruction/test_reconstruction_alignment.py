"""Unit tests of the alignment solvers on small synthetic data, no SfM: scaled trimmed ICP,
FPFH + RANSAC, projected-mask voting and the whole robot-appearance method on an L-shaped
"robot"; the anchoring refinement on simulated stills; 2D-3D descriptor matching; and the
FK-posed robot surface and wrist camera against pybullet."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.core.geometry import Sim3, sim3_error, sim3_from_camera_pairs
from services.reconstruction.anchor import (
    ModelFeatureIndex,
    StillRegistration,
    refine_sim3_on_reprojection,
)
from services.reconstruction.robot_align import (
    CameraView,
    ModelObservations,
    PosedRobotSurface,
    RobotAlignParams,
    align_by_robot_appearance,
    coarse_register_fpfh,
    count_seen_through,
    initial_from_one_still,
    projected_robot_masks,
    scaled_icp,
    select_coarse_candidate,
    vote_robot_points,
)

pytest.importorskip("open3d")

# The SfM frame of these tests: an arbitrary similarity away from the robot base frame.
ROBOT_FROM_SFM = Sim3(
    0.31, Rotation.from_rotvec([0.4, -1.1, 2.0]).as_matrix(), np.array([0.7, -0.2, 0.5])
)


def box(size, centre):
    """Vertices (8, 3) and triangles (12, 3) of an axis-aligned box (meters)."""
    hx, hy, hz = (s / 2 for s in size)
    v = np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
    return v + np.asarray(centre), np.array(faces)


def make_robot_surface() -> PosedRobotSurface:
    """An asymmetric stand-in for a posed arm: a column, an arm reaching along +x, a hand."""
    parts = [
        box((0.12, 0.12, 0.5), (0.0, 0.0, 0.25)),
        box((0.45, 0.08, 0.08), (0.2, 0.0, 0.5)),
        box((0.06, 0.14, 0.12), (0.42, 0.03, 0.42)),
    ]
    vertices, faces, offset = [], [], 0
    for v, f in parts:
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    return PosedRobotSurface(np.concatenate(vertices), np.concatenate(faces))


def perturbed(truth: Sim3, mm: float, deg: float, percent: float) -> Sim3:
    delta = Sim3(
        1 + percent / 100,
        Rotation.from_rotvec(np.radians(deg) * np.array([0.6, 0.0, 0.8])).as_matrix(),
        np.array([mm, -mm, mm]) / 1000 / math.sqrt(3),
    )
    return delta.compose(truth)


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


def look_at(eye, target) -> np.ndarray:
    """camera-to-frame pose (OpenCV axes: x right, y down, z forward), z up in the frame."""
    forward = np.asarray(target, float) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, np.cross(forward, right), forward], axis=1)
    pose[:3, 3] = eye
    return pose


def make_observations(surface: PosedRobotSurface, rng: np.random.Generator):
    """A synthetic 'SfM model': points on the robot and on a floor around it (robot frame),
    eight cameras on a ring, every point observed where it projects and is not hidden by
    the robot. Returns (ModelObservations in the SfM frame, is_robot (P,))."""
    import open3d as o3d
    import pycolmap

    robot_pts = surface.sample(500, rng)
    floor = np.c_[rng.uniform(-0.6, 0.9, 1500), rng.uniform(-0.7, 0.7, 1500), np.zeros(1500)]
    floor = floor[np.hypot(floor[:, 0], floor[:, 1]) > 0.1]
    world = np.concatenate([robot_pts, floor])
    is_robot = np.r_[np.ones(len(robot_pts), bool), np.zeros(len(floor), bool)]
    camera = pycolmap.Camera(model="PINHOLE", width=160, height=120, params=[140, 140, 80, 60])
    views, obs_point, obs_view, obs_xy = [], [], [], []
    for k, azimuth in enumerate(np.linspace(0, 2 * np.pi, 8, endpoint=False)):
        eye = np.array([0.2 + 1.3 * np.cos(azimuth), 1.3 * np.sin(azimuth), 0.9])
        robot_from_cam = look_at(eye, (0.15, 0.0, 0.25))
        cam_pts = (world - eye) @ robot_from_cam[:3, :3]
        uv = cam_pts[:, :2] / cam_pts[:, 2:3] * 140 + [80, 60]
        inside = (cam_pts[:, 2] > 0) & (uv >= 0).all(1) & (uv < [160, 120]).all(1)
        dirs = world - eye
        depth = np.linalg.norm(dirs, axis=1)
        rays = np.c_[np.broadcast_to(eye, dirs.shape), dirs / depth[:, None]].astype(np.float32)
        hit = surface.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        seen = inside & (hit >= depth - 2e-3)
        sfm_from_cam = ROBOT_FROM_SFM.inverse().apply_to_pose(robot_from_cam)
        views.append(CameraView(k, f"view_{k}", camera, sfm_from_cam, stride=1))
        obs_point.append(np.flatnonzero(seen))
        obs_view.append(np.full(seen.sum(), k))
        obs_xy.append(uv[seen] + 0.5)  # COLMAP pixels: the first centre at 0.5
    observations = ModelObservations(
        views=tuple(views),
        point_ids=np.arange(len(world)),
        xyz=ROBOT_FROM_SFM.inverse().apply(world),
        obs_point=np.concatenate(obs_point),
        obs_view=np.concatenate(obs_view),
        obs_xy=np.concatenate(obs_xy),
    )
    return observations, is_robot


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


def simulated_still(name, robot_from_cam, world_pts, rng, noise_px=0.3):
    """A registered still seeing world points (robot frame) with a 640x480 pinhole camera."""
    cam_params = (500.0, 500.0, 320.5, 240.5)
    cam = (world_pts - robot_from_cam[:3, 3]) @ robot_from_cam[:3, :3]
    xy = cam[:, :2] / cam[:, 2:3] * 500.0 + [320.5, 240.5]
    keep = (cam[:, 2] > 0) & (xy > 0).all(1) & (xy < [640, 480]).all(1)
    xy = xy[keep] + rng.normal(scale=noise_px, size=(keep.sum(), 2))
    # The still's pose from PnP carries its own error: a few mm and a few tenths of a degree.
    noisy = robot_from_cam.copy()
    noisy[:3, 3] += rng.normal(scale=0.003, size=3)
    noisy[:3, :3] = (
        Rotation.from_rotvec(rng.normal(scale=0.004, size=3)).as_matrix() @ noisy[:3, :3]
    )
    return StillRegistration(
        name=name,
        success=True,
        status="ok",
        reason="simulated",
        matches=int(keep.sum()),
        inliers=int(keep.sum()),
        sfm_from_camera=ROBOT_FROM_SFM.inverse().apply_to_pose(noisy),
        robot_base_from_camera=robot_from_cam,
        inlier_xy=xy,
        inlier_xyz=ROBOT_FROM_SFM.inverse().apply(world_pts[keep]),
        camera_params=cam_params,
    )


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


def make_manifest(robot: str, joints: list[float]):
    from services.core.manifest import parse_manifest
    from services.synthetic.capture import default_fixed_camera, default_wrist_camera

    return parse_manifest(
        {
            "robot": {
                "name": robot,
                "capture_joint_positions": joints,
                "base_pose": {"position": [0.02, -0.01, 0.0]},
            },
            "cameras": {
                "fixed": default_fixed_camera().model_dump(mode="json"),
                "wrist": default_wrist_camera().model_dump(mode="json"),
            },
            "instruction": "pick the block",
        }
    )


@pytest.mark.parametrize(
    ("robot", "joints"),
    [
        ("panda", [0.1, -0.6, 0.2, -2.2, 0.1, 1.7, 0.7]),
        ("xarm7", [0.2, 0.1, -0.1, 1.1, 0.1, 1.2, 0.3]),
    ],
)
def test_wrist_camera_pose_matches_the_captures_pybullet_fk(robot, joints):
    pytest.importorskip("pybullet")
    from services.core.geometry import pose_from_wxyz
    from services.reconstruction.anchor import wrist_camera_pose
    from services.robots import get_robot
    from services.synthetic.world import _posed_visuals

    manifest = make_manifest(robot, joints)
    base = pose_from_wxyz(manifest.robot.base_pose.position, (1, 0, 0, 0))
    # The capture renders the wrist still from pybullet's FK of the same link (ground truth).
    base_from_link, _ = _posed_visuals(get_robot(robot), joints, base, meshes=False)
    hand_eye = manifest.cameras.wrist.hand_eye
    expected = base_from_link @ pose_from_wxyz(hand_eye.position, hand_eye.orientation_wxyz)
    np.testing.assert_allclose(wrist_camera_pose(manifest), expected, atol=1e-6)


def test_fk_posed_surface_matches_the_robot_pybullet_renders():
    pytest.importorskip("pybullet")
    import trimesh

    from services.core.geometry import pose_from_wxyz
    from services.robots import get_robot
    from services.synthetic.world import posed_robot_mesh

    # xarm7: its meshes load in well under a second (the Panda's take about 10 s).
    joints = [0.2, 0.1, -0.1, 1.1, 0.1, 1.2, 0.3]
    manifest = make_manifest("xarm7", joints)
    base = pose_from_wxyz(manifest.robot.base_pose.position, (1, 0, 0, 0))
    surface = PosedRobotSurface.from_manifest(manifest)
    reference = posed_robot_mesh(get_robot("xarm7"), joints, base)
    samples, _ = trimesh.sample.sample_surface(reference, 3000, seed=0)
    _, distance = surface.closest_points(samples)
    assert np.quantile(distance, 0.99) < 1e-4


def test_the_pose_search_finds_the_robot_standing_on_the_floor_without_any_estimate():
    from services.reconstruction.pose_search import search_robot_pose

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
    from services.reconstruction.pose_search import PoseSearchParams, search_robot_pose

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


def test_the_silhouette_term_pins_a_robot_whose_points_are_few_and_noisy():
    from services.reconstruction.robot_align import silhouette_refine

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
