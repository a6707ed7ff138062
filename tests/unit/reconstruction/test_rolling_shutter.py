"""Rolling-shutter bundle adjustment on a synthetic scene whose observations are made with a
known readout: the readout is recovered, the refined cameras are closer to the truth than a
global-shutter adjustment of the same observations, and a global-shutter capture is left as
it was."""

from __future__ import annotations

import numpy as np
import pytest

from services.core.geometry import sim3_from_camera_pairs
from services.reconstruction.rolling_shutter import (
    Observations,
    RollingShutterParams,
    refine,
    rodrigues,
    velocities,
)

WIDTH, HEIGHT, FOCAL = 480, 360, 400.0


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world rotation of a camera at `center` looking at `target` (y down)."""
    forward = target - center
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def pose_at(t: float, speed: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A hand-held orbit: ~57 deg/s around the scene (times `speed`) with a wobble in height
    and aim."""
    t = speed * t
    angle = 1.0 * t
    center = np.array([np.cos(angle), np.sin(angle), 0.5 + 0.05 * np.sin(7 * t)])
    target = np.array([0.05 * np.sin(5 * t), 0.05 * np.cos(3 * t), 0.0])
    return look_at(center, target), center


def synthetic(
    readout_s: float, seed: int = 0, speed: float = 1.0
) -> tuple[Observations, np.ndarray, np.ndarray]:
    """Observations of 300 points from 24 frames at 10 frames/s (each observation made from
    the camera at its row's time), starting from the true mid-row poses; with the true
    rotations and centres."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.3, 0.3, size=(300, 3))
    times = np.arange(24) / 10.0
    image, point, normalized, rows = [], [], [], []
    for i, t in enumerate(times):
        for j, x in enumerate(points):
            u = 0.0
            for _ in range(6):
                rotation, center = pose_at(t + u * readout_s, speed)
                cam = rotation @ (x - center)
                px = FOCAL * cam[:2] / cam[2] + [WIDTH / 2, HEIGHT / 2]
                u = px[1] / HEIGHT - 0.5
            if not (0 <= px[0] < WIDTH and 0 <= px[1] < HEIGHT):
                continue
            px = px + rng.normal(0, 0.2, 2)
            image.append(i)
            point.append(j)
            normalized.append((px - [WIDTH / 2, HEIGHT / 2]) / FOCAL)
            rows.append(px[1] / HEIGHT - 0.5)
    truth = [pose_at(t, speed) for t in times]
    rotations = np.stack([r for r, _ in truth])
    centers = np.stack([c for _, c in truth])
    obs = Observations(
        rotations=rotations,
        centers=centers,
        times=times,
        points=points + rng.normal(0, 0.002, points.shape),
        image=np.asarray(image),
        point=np.asarray(point),
        normalized=np.asarray(normalized),
        rows=np.asarray(rows),
        focal=np.full(len(image), FOCAL),
    )
    return obs, rotations, centers


def camera_error_mm(obs: Observations, rotations, centers) -> float:
    """Median camera-centre error (mm) after the best similarity to the truth."""

    def poses(rot, cen):
        out = np.tile(np.eye(4), (len(rot), 1, 1))
        out[:, :3, :3] = np.transpose(rot, (0, 2, 1))
        out[:, :3, 3] = cen
        return out

    fit = sim3_from_camera_pairs(poses(obs.rotations, obs.centers), poses(rotations, centers))
    placed = np.stack([fit.apply_to_pose(p) for p in poses(obs.rotations, obs.centers)])
    return float(1000 * np.median(np.linalg.norm(placed[:, :3, 3] - centers, axis=1)))


def test_velocities_of_a_steady_turn():
    times = np.arange(5) / 10.0
    rotations = rodrigues(np.outer(times, [0.0, 0.0, 2.0]))
    centers = np.outer(times, [1.0, 0.0, 0.0])
    omega, velocity = velocities(rotations, centers, times)
    assert np.allclose(omega, [0.0, 0.0, 2.0], atol=1e-9)
    assert np.allclose(velocity, [1.0, 0.0, 0.0], atol=1e-9)


def test_readout_is_recovered_and_the_bend_removed():
    obs, rotations, centers = synthetic(readout_s=0.03)
    # What a global-shutter adjustment makes of these observations: the bent model.
    bent, gs = refine(obs, RollingShutterParams(readout_s=0.0, min_readout_s=0.0))
    assert gs.applied
    refined, fit = refine(bent, RollingShutterParams())
    assert fit.applied and fit.estimated
    assert fit.readout_s == pytest.approx(0.03, rel=0.15)
    assert fit.readout_s > RollingShutterParams().min_readout_sigmas * fit.readout_sigma_s > 0
    assert fit.rms_after_px < gs.rms_after_px
    assert camera_error_mm(refined, rotations, centers) < 0.5 * camera_error_mm(
        bent, rotations, centers
    )


def test_a_global_shutter_capture_is_left_as_it_was():
    obs, _, _ = synthetic(readout_s=0.0, seed=1)
    gs, _ = refine(obs, RollingShutterParams(readout_s=0.0, min_readout_s=0.0))
    out, fit = refine(gs, RollingShutterParams())
    assert not fit.applied
    assert fit.readout_s < RollingShutterParams().min_readout_s
    assert out is gs
    assert "global-shutter" in fit.reason


def test_a_readout_the_motion_cannot_reveal_is_not_applied():
    # The camera barely moves between frames (a fiftieth of the orbit's speed): whatever
    # readout the fit lands on, its standard error dwarfs it.
    obs, _, _ = synthetic(readout_s=0.0, seed=3, speed=0.02)
    out, fit = refine(obs, RollingShutterParams(min_readout_s=0.0))
    assert not fit.applied and out is obs
    assert "not significant" in fit.reason, fit.reason


def test_a_given_readout_is_used_not_estimated():
    obs, _, _ = synthetic(readout_s=0.02, seed=2)
    _, fit = refine(obs, RollingShutterParams(readout_s=0.02))
    assert fit.applied and not fit.estimated
    assert fit.readout_s == 0.02


def test_too_few_observations_are_not_refined():
    obs, _, _ = synthetic(readout_s=0.03)
    out, fit = refine(obs, RollingShutterParams(min_observations=10**6))
    assert out is obs and not fit.applied and "too few" in fit.reason


def test_params_are_validated():
    with pytest.raises(ValueError):
        RollingShutterParams(readout_s=0.5)
    with pytest.raises(ValueError):
        RollingShutterParams(max_readout_s=0.0)
