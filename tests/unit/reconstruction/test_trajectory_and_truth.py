"""The mis-registration filter of SfM (trajectory_jumps) and the robust ground-truth fit, on
hand-held orbits from the capture generator seen through a known similarity, with frames
deliberately put in the wrong place."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.geometry import Sim3, sim3_error, sim3_from_camera_pairs
from services.reconstruction.evaluation import (
    CameraPairs,
    alignment_errors,
    fit_truth_robustly,
    per_frame_camera_errors,
)
from services.reconstruction.sfm import SfmParams, SfmReport, trajectory_jumps
from services.synthetic.orbit import HandHeldOrbit

FRAMES = 48
VIDEO_S = 4.0


def _orbit_poses(seed: int) -> np.ndarray:
    """(FRAMES, 4, 4) robot_base_from_camera along a seeded hand-held orbit (meters)."""
    rng = np.random.default_rng(seed)
    orbit = HandHeldOrbit.draw(
        rng, centre=(0.45, 0.0, 0.05), aim=(0.3, 0.0, 0.2), duration_s=VIDEO_S
    )
    return np.stack([orbit.pose_at(t) for t in np.linspace(0, VIDEO_S, FRAMES)])


SFM_FROM_ROBOT = Sim3(
    0.37, np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]), np.array([2.0, -1, 0.5])
)


def _to_sfm(poses: np.ndarray, rng: np.random.Generator, noise_m: float = 0.0005) -> np.ndarray:
    """The poses in an SfM frame (SFM_FROM_ROBOT), each centre jittered by noise_m."""
    out = np.stack([SFM_FROM_ROBOT.apply_to_pose(p) for p in poses])
    out[:, :3, 3] += SFM_FROM_ROBOT.scale * rng.normal(0, noise_m, (len(poses), 3))
    return out


def _misplace(pose: np.ndarray, offset_m, yaw_deg: float) -> np.ndarray:
    out = pose.copy()
    a = np.radians(yaw_deg)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    out[:3, :3] = rz @ out[:3, :3]
    out[:3, 3] += np.asarray(offset_m)
    return out


def _check(sfm_poses: np.ndarray):
    centres = sfm_poses[:, :3, 3]
    dirs = sfm_poses[:, :3, 2]
    return trajectory_jumps(np.arange(len(sfm_poses), dtype=float), centres, dirs)


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_a_smooth_hand_held_path_keeps_every_frame(seed: int):
    poses = _to_sfm(_orbit_poses(seed), np.random.default_rng(seed))
    check = _check(poses)
    assert not check.misregistered.any(), check.jump.round(1)
    assert check.jump.max() < 0.6 * SfmParams().max_trajectory_jump


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_frames_registered_off_the_path_are_found(seed: int):
    """Two adjacent frames 3 m away (the brick-wall case), one 6 cm off, one turned 4 degrees
    in place, and the first frame 1 m off: all found, no good frame dropped."""
    truth = _orbit_poses(seed)
    wrong = truth.copy()
    wrong[20] = _misplace(truth[20], (2.1, -2.0, 0.4), 30)
    wrong[21] = _misplace(truth[21], (2.2, -2.1, 0.4), 31)
    wrong[33] = _misplace(truth[33], (0.0, 0.06, 0.0), 0.0)
    wrong[40] = _misplace(truth[40], (0.0, 0.0, 0.0), 4.0)
    wrong[0] = _misplace(truth[0], (1.0, 0.0, 0.0), 0.0)
    check = _check(_to_sfm(wrong, np.random.default_rng(seed)))
    assert sorted(np.flatnonzero(check.misregistered)) == [0, 20, 21, 33, 40], check.jump.round(1)


def test_the_report_counts_dropped_frames_and_old_reports_still_load():
    report = SfmReport(
        frames=48, registered=46, registered_fraction=46 / 48, models=1, points=10,
        observations=30, mean_reprojection_error_px=0.3, mean_track_length=3.0, camera=None,
        timings_s={}, params={}, misregistered=2,
        misregistered_frames=["frame_0020.png", "frame_0021.png"],
    )  # fmt: skip
    assert report.misregistered_fraction == pytest.approx(2 / 48)
    data = report.to_dict()
    assert data["misregistered"] == 2
    for key in ("misregistered", "misregistered_frames"):
        data.pop(key)
    assert SfmReport(**data).misregistered == 0
    with pytest.raises(ValueError):
        SfmParams(max_trajectory_jump=-1)


def _pairs(sfm_poses: np.ndarray, truth: np.ndarray) -> CameraPairs:
    names = tuple(f"frame_{k:04d}.png" for k in range(len(truth)))
    return CameraPairs(names, sfm_poses, truth)


def test_the_truth_fit_leaves_out_misregistered_frames_and_says_which():
    """Least squares over all frames is decimetres off with two frames 3 m away; the robust
    fit is within a millimetre and names the two."""
    rng = np.random.default_rng(7)
    truth = _orbit_poses(7)
    sfm_poses = _to_sfm(truth, rng)
    for k in (20, 21):
        sfm_poses[k] = SFM_FROM_ROBOT.apply_to_pose(_misplace(truth[k], (2.5, -1.8, 0.3), 25))
    reference = SFM_FROM_ROBOT.inverse()
    fit = fit_truth_robustly(_pairs(sfm_poses, truth))
    assert fit.outliers == ("frame_0020.png", "frame_0021.png")
    assert sim3_error(fit.robot_base_from_sfm, reference).translation_mm < 1.0
    assert fit.inlier_cameras["frames"] == FRAMES - 2 and fit.inlier_cameras["max_mm"] < 3.0
    naive = sim3_from_camera_pairs(sfm_poses, truth)
    assert sim3_error(naive, reference).translation_mm > 50.0


def test_a_clean_capture_loses_no_frame_to_the_truth_fit():
    truth = _orbit_poses(3)
    fit = fit_truth_robustly(_pairs(_to_sfm(truth, np.random.default_rng(3)), truth))
    assert fit.outliers == ()


class _Alignment:
    def __init__(self, estimate: Sim3):
        self.robot_base_from_sfm = estimate
        self.anchor = None
        self.robot = None


def test_per_frame_camera_errors_sit_beside_the_sim3_error():
    truth = _orbit_poses(4)
    sfm_poses = _to_sfm(truth, np.random.default_rng(4), noise_m=0.0)
    reference = SFM_FROM_ROBOT.inverse()
    shifted = Sim3(
        reference.scale * 1.01, reference.rotation, reference.translation + np.array([0.003, 0, 0])
    )
    position_mm, angle_deg = per_frame_camera_errors(shifted, sfm_poses, truth)
    # 1 % scale about the SfM origin plus 3 mm: every camera is off by more than 0 mm.
    assert position_mm.min() > 0.5 and np.allclose(angle_deg, 0, atol=1e-6)
    errors = alignment_errors(_Alignment(shifted), reference, _pairs(sfm_poses, truth))
    cameras = errors["final"]["cameras"]
    assert cameras["frames"] == FRAMES
    assert cameras["median_mm"] <= cameras["p95_mm"] <= cameras["max_mm"]
    assert cameras["max_mm"] == pytest.approx(position_mm.max(), abs=1e-3)
    assert errors["final"]["scale_error"] == pytest.approx(0.01)


def test_the_reconstruct_step_gates_on_the_share_of_dropped_frames():
    from services.reconstruction.align.gates import QualityGates
    from services.reconstruction.run import misregistration_gate

    def report(kept: int, dropped: int) -> SfmReport:
        return SfmReport(
            frames=48, registered=kept, registered_fraction=kept / 48, models=1, points=10,
            observations=30, mean_reprojection_error_px=0.3, mean_track_length=3.0,
            camera=None, timings_s={}, params={}, misregistered=dropped,
            misregistered_frames=[f"frame_{k:04d}.png" for k in range(dropped)],
        )  # fmt: skip

    gates = QualityGates()
    ok = misregistration_gate(gates, report(46, 2))
    assert ok.passed and ok.value == pytest.approx(2 / 48) and "2 of 48" in ok.message
    bad = misregistration_gate(gates, report(36, 12))
    assert not bad.passed and "repetitive texture" in bad.message
    assert misregistration_gate(QualityGates(max_misregistered_fraction=0.3), report(36, 12)).passed
    with pytest.raises(ValueError):
        QualityGates(max_misregistered_fraction=1.5)
