"""Unit tests of services/core/geometry.py: quaternion orders, rotations and pose matrices in
both roundings, the one yaw (decided on a tilted object), Sim3 algebra, Umeyama, the
similarity from camera pairs and the error metrics, on seeded random transforms."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.core.geometry import (
    Sim3,
    invert_rigid,
    mean_rotation,
    pose_matrix,
    project_to_rotation,
    ransac_plane,
    rotation_angle_deg,
    rotation_from_wxyz,
    rotation_to_wxyz,
    sim3_error,
    sim3_from_camera_pairs,
    umeyama,
    wxyz_to_xyzw,
    xyzw_to_wxyz,
    yaw_of,
)
from tests.factories.paths import EXAMPLES


def random_sim3(rng: np.random.Generator, scale_range=(0.2, 5.0)) -> Sim3:
    return Sim3(
        float(rng.uniform(*scale_range)),
        Rotation.random(random_state=rng).as_matrix(),
        rng.uniform(-2.0, 2.0, 3),
    )


def random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    poses[:, :3, 3] = rng.uniform(-1.5, 1.5, (n, 3))
    return poses


def test_sim3_matrix_inverse_and_compose_agree_with_4x4_algebra():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = random_sim3(rng), random_sim3(rng)
        np.testing.assert_allclose((a @ b).matrix(), a.matrix() @ b.matrix(), atol=1e-12)
        np.testing.assert_allclose(a.inverse().matrix(), np.linalg.inv(a.matrix()), atol=1e-10)
        np.testing.assert_allclose(Sim3.from_matrix(a.matrix()).matrix(), a.matrix(), atol=1e-12)
        p = rng.normal(size=(7, 3))
        homogeneous = (a.matrix() @ np.c_[p, np.ones(7)].T).T[:, :3]
        np.testing.assert_allclose(a.apply(p), homogeneous, atol=1e-12)
        np.testing.assert_allclose(a.inverse().apply(a.apply(p)), p, atol=1e-10)


def test_apply_to_pose_maps_the_centre_and_rotates_the_axes():
    rng = np.random.default_rng(1)
    sim = random_sim3(rng)
    pose = random_poses(rng, 1)[0]
    out = sim.apply_to_pose(pose)
    np.testing.assert_allclose(out[:3, 3], sim.apply(pose[:3, 3]), atol=1e-12)
    np.testing.assert_allclose(out[:3, :3], sim.rotation @ pose[:3, :3], atol=1e-12)
    np.testing.assert_allclose(out[:3, :3].T @ out[:3, :3], np.eye(3), atol=1e-12)


def test_sim3_refuses_malformed_values():
    with pytest.raises(ValueError, match="scale"):
        Sim3(0.0, np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="proper rotation"):
        Sim3(1.0, np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(ValueError, match="proper rotation"):
        Sim3(1.0, 1.01 * np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="translation"):
        Sim3(1.0, np.eye(3), np.zeros(4))


def test_sim3_round_trips_through_its_dict():
    sim = random_sim3(np.random.default_rng(2))
    again = Sim3.from_dict(sim.to_dict())
    np.testing.assert_allclose(again.matrix(), sim.matrix(), atol=1e-12)
    w, x, y, z = sim.to_dict()["orientation_wxyz"]
    assert w >= 0
    np.testing.assert_allclose(rotation_from_wxyz((w, x, y, z)), sim.rotation, atol=1e-12)


def test_quaternion_helpers_round_trip_and_match_scipy():
    rng = np.random.default_rng(3)
    for r in Rotation.random(10, random_state=rng):
        q = rotation_to_wxyz(r.as_matrix())
        np.testing.assert_allclose(rotation_from_wxyz(q), r.as_matrix(), atol=1e-12)
    pose = pose_matrix((0.1, 0.2, 0.3), (math.cos(0.25), 0, 0, math.sin(0.25)))
    np.testing.assert_allclose(pose[:3, 3], (0.1, 0.2, 0.3))
    assert rotation_angle_deg(pose[:3, :3]) == pytest.approx(math.degrees(0.5))
    np.testing.assert_allclose(invert_rigid(pose), np.linalg.inv(pose), atol=1e-12)


def test_rotation_angle_is_accurate_for_tiny_and_half_turns():
    for angle in (1e-7, 1e-3, 1.0, math.pi - 1e-6, math.pi):
        r = Rotation.from_rotvec([0.3 * angle, -0.4 * angle, 0.866 * angle]).as_matrix()
        norm = np.linalg.norm([0.3, -0.4, 0.866])
        assert rotation_angle_deg(r) == pytest.approx(math.degrees(angle * norm), rel=1e-6)


def test_project_to_rotation_returns_the_nearest_proper_rotation():
    rng = np.random.default_rng(4)
    r = Rotation.random(random_state=rng).as_matrix()
    noisy = r + 1e-3 * rng.normal(size=(3, 3))
    fixed = project_to_rotation(noisy)
    np.testing.assert_allclose(fixed.T @ fixed, np.eye(3), atol=1e-12)
    assert np.linalg.det(fixed) == pytest.approx(1.0)
    assert rotation_angle_deg(fixed.T @ r) < 0.2


def test_umeyama_recovers_a_random_similarity_exactly():
    rng = np.random.default_rng(5)
    for _ in range(10):
        truth = random_sim3(rng)
        src = rng.normal(size=(30, 3))
        found = umeyama(src, truth.apply(src))
        np.testing.assert_allclose(found.matrix(), truth.matrix(), atol=1e-9)
        rigid = umeyama(
            src, Sim3(1.0, truth.rotation, truth.translation).apply(src), with_scale=False
        )
        assert rigid.scale == 1.0
        np.testing.assert_allclose(rigid.rotation, truth.rotation, atol=1e-9)


def test_umeyama_weights_silence_an_outlier():
    rng = np.random.default_rng(6)
    truth = random_sim3(rng)
    src = rng.normal(size=(12, 3))
    dst = truth.apply(src)
    dst[0] += 5.0
    weights = np.ones(12)
    weights[0] = 0.0
    assert sim3_error(umeyama(src, dst), truth).translation_m > 0.01
    found = umeyama(src, dst, weights=weights)
    assert sim3_error(found, truth).translation_m < 1e-9


def test_umeyama_refuses_data_that_cannot_fix_a_similarity():
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        umeyama(line, line)
    with pytest.raises(ValueError, match="same shape"):
        umeyama(np.zeros((4, 3)), np.zeros((5, 3)))


def test_sim3_from_camera_pairs_recovers_the_frame_change():
    rng = np.random.default_rng(7)
    for n in (2, 3, 10):
        b_from_a = random_sim3(rng)
        in_a = random_poses(rng, n)
        in_b = np.stack([b_from_a.apply_to_pose(p) for p in in_a])
        found = sim3_from_camera_pairs(in_a, in_b)
        np.testing.assert_allclose(found.matrix(), b_from_a.matrix(), atol=1e-9)


def test_sim3_from_camera_pairs_averages_noise_over_cameras():
    rng = np.random.default_rng(8)
    b_from_a = random_sim3(rng, scale_range=(0.2, 0.4))  # SfM units are arbitrary
    in_a = random_poses(rng, 40)
    in_b = np.stack([b_from_a.apply_to_pose(p) for p in in_a])
    in_b[:, :3, 3] += rng.normal(scale=0.001, size=(40, 3))  # 1 mm centre noise
    for k in range(40):
        in_b[k, :3, :3] = (
            Rotation.from_rotvec(rng.normal(scale=1e-3, size=3)).as_matrix() @ in_b[k, :3, :3]
        )
    error = sim3_error(sim3_from_camera_pairs(in_a, in_b), b_from_a)
    assert error.translation_mm < 1.0
    assert error.rotation_deg < 0.05
    assert error.scale_error_percent < 0.1


def test_sim3_from_camera_pairs_refuses_underdetermined_input():
    poses = random_poses(np.random.default_rng(9), 2)
    with pytest.raises(ValueError, match="at least 2"):
        sim3_from_camera_pairs(poses[:1], poses[:1])
    same = np.stack([poses[0], poses[0]])
    with pytest.raises(ValueError, match="coincide"):
        sim3_from_camera_pairs(same, poses)
    with pytest.raises(ValueError, match="pose stacks"):
        sim3_from_camera_pairs(poses, poses[:, :3])


def test_mean_rotation_of_symmetric_perturbations_is_the_centre():
    centre = Rotation.from_rotvec([0.2, -0.1, 0.5])
    tilt = Rotation.from_rotvec([0.05, 0.0, 0.0])
    rotations = np.stack([(centre * tilt).as_matrix(), (centre * tilt.inv()).as_matrix()])
    np.testing.assert_allclose(mean_rotation(rotations), centre.as_matrix(), atol=1e-12)


def test_sim3_error_reads_known_offsets_in_the_target_frame():
    rng = np.random.default_rng(10)
    truth = random_sim3(rng)
    assert sim3_error(truth, truth).translation_m == pytest.approx(0.0, abs=1e-12)
    shift = Sim3(1.0, np.eye(3), [0.003, 0.004, 0.0])  # 5 mm in the target frame
    error = sim3_error(shift @ truth, truth)
    assert error.translation_mm == pytest.approx(5.0)
    assert error.rotation_deg == pytest.approx(0.0, abs=1e-9)
    turn = Sim3(1.01, Rotation.from_rotvec([0, 0, math.radians(2.0)]).as_matrix(), np.zeros(3))
    points = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    error = sim3_error(turn @ truth, truth, points=points)
    assert error.rotation_deg == pytest.approx(2.0)
    assert error.scale_error_percent == pytest.approx(1.0)
    assert error.translation_m == pytest.approx(0.0, abs=1e-12)  # the origin did not move
    expected = np.linalg.norm(turn.apply(points[0]) - points[0])
    assert error.max_displacement_m == pytest.approx(expected)
    assert set(error.to_dict()) >= {"translation_mm", "rotation_deg", "scale_error_percent"}


# --------------------------------------------------------------------------- quaternions, poses


def _unit_quaternions(n: int, seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _yaw_only(yaw: np.ndarray) -> np.ndarray:
    zero = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), zero, zero, np.sin(yaw / 2)], 1)


def _example_orientations() -> list[list[float]]:
    """Every object's initial orientation (wxyz) in the bundled examples."""
    out = []
    for path in sorted(EXAMPLES.glob("*/manifest.json")):
        out += [
            o["initial_pose"]["orientation_wxyz"] for o in json.loads(path.read_text())["objects"]
        ]
    assert out
    return out


def test_quaternion_orders_round_trip():
    q = (0.5, -0.1, 0.7, 0.2)
    assert wxyz_to_xyzw(q) == [-0.1, 0.7, 0.2, 0.5]
    np.testing.assert_array_equal(xyzw_to_wxyz(wxyz_to_xyzw(q)), q)


def test_both_roundings_are_the_same_rotation_and_scipy_is_bit_for_bit_scipy():
    for q in _unit_quaternions(200, seed=4):
        closed = rotation_from_wxyz(q)
        scipy_rounded = rotation_from_wxyz(q, rounding="scipy")
        np.testing.assert_array_equal(
            scipy_rounded, Rotation.from_quat(wxyz_to_xyzw(q)).as_matrix()
        )
        np.testing.assert_allclose(closed, scipy_rounded, rtol=0, atol=1e-15)
        np.testing.assert_allclose(closed.T @ closed, np.eye(3), atol=1e-15)
    # Not unit: both normalise first.
    np.testing.assert_allclose(
        rotation_from_wxyz((2.0, 0, 0, 2.0)),
        rotation_from_wxyz((math.sqrt(0.5), 0, 0, math.sqrt(0.5))),
        atol=1e-15,
    )
    np.testing.assert_allclose(
        rotation_from_wxyz((0, 0, 0, 3.0), rounding="scipy"), np.diag([-1.0, -1.0, 1.0])
    )
    with pytest.raises(ValueError, match="rounding"):
        rotation_from_wxyz((1, 0, 0, 0), rounding="fast")  # type: ignore[arg-type]


def test_the_roundings_differ_in_the_last_bit_but_agree_on_axis_aligned_turns():
    """Why `rounding` exists: the demo dataset depends on both, bit for bit."""
    qs = _unit_quaternions(1000, seed=5)
    differ = sum(
        not np.array_equal(rotation_from_wxyz(q), rotation_from_wxyz(q, rounding="scipy"))
        for q in qs
    )
    assert differ > 500
    for q in [(1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1)]:  # incl. top-down
        np.testing.assert_array_equal(
            rotation_from_wxyz(q), rotation_from_wxyz(q, rounding="scipy")
        )


def test_pose_matrix_places_the_rotation_and_the_position():
    q = (math.cos(0.3), 0.0, math.sin(0.3), 0.0)
    for rounding in ("closed_form", "scipy"):
        pose = pose_matrix([0.4, -0.2, 0.1], q, rounding=rounding)
        np.testing.assert_array_equal(pose[:3, :3], rotation_from_wxyz(q, rounding=rounding))
        np.testing.assert_array_equal(pose[:3, 3], [0.4, -0.2, 0.1])
        np.testing.assert_array_equal(pose[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(pose_matrix((1.0, 2.0, 3.0))[:3, :3], np.eye(3))


# ----------------------------------------------------------------------------------- yaw


def test_yaw_of_a_tilted_object_is_the_heading_of_its_x_axis_on_the_table():
    """An object rolled 30 deg about its x axis, then turned 40 deg about world z: what the
    planners need (a top-down grasp along the object, a footprint on the table) is where its
    x axis points on the table, atan2(R[1, 0], R[0, 0]) = 40 deg. Intrinsic "ZYX" gives that
    (R = Rz(yaw) Ry Rx, yaw applied last about the world z); extrinsic "zyx", which
    tamp/execute.py used, decomposes R = Rx Ry Rz instead and says 36 deg: wrong for tilted
    objects. The same holds for a pitch about y."""
    for tilt_axis in ("x", "y"):
        r = Rotation.from_euler("z", 40, degrees=True) * Rotation.from_euler(
            tilt_axis, 30, degrees=True
        )
        x, y, z, w = r.as_quat()
        m = r.as_matrix()
        heading = math.degrees(math.atan2(m[1, 0], m[0, 0]))
        assert heading == pytest.approx(40.0, abs=1e-9)
        assert math.degrees(yaw_of((w, x, y, z))) == pytest.approx(heading, abs=1e-9)
        extrinsic = math.degrees(r.as_euler("zyx")[0])
        assert abs(extrinsic - 40.0) > 3.0  # the rejected definition


def test_yaw_of_is_bit_identical_to_every_former_helper_on_upright_objects():
    """What the demo sees: yaw-only orientations (the examples' objects and random yaws). The
    former helpers were intrinsic "ZYX" (augment/generate.py `_yaw`, particles
    `footprint_corners`, placements' initial heading) and extrinsic "zyx" (tamp/execute.py
    `_yaw_of`): yaw_of equals both bit for bit there. placements' `_yaw_of` / `PoseSet.yaws`
    took atan2 of scipy's matrix: the same angle, but 1 ulp apart on some yaws (the demo's
    settled bowl is one), so they keep that rounding through rounding="atan2"."""
    upright = np.concatenate(
        [
            np.asarray(_example_orientations(), dtype=np.float64),
            _yaw_only(np.random.default_rng(6).uniform(-math.pi, math.pi, 10_000)),
        ]
    )
    mine = np.array([yaw_of(q) for q in upright])
    xyzw = [wxyz_to_xyzw(q) for q in upright]
    intrinsic = np.array([Rotation.from_quat(q).as_euler("ZYX")[0] for q in xyzw])
    extrinsic = np.array([Rotation.from_quat(q).as_euler("zyx")[0] for q in xyzw])
    np.testing.assert_array_equal(mine, intrinsic)
    np.testing.assert_array_equal(mine, extrinsic)
    np.testing.assert_array_equal(yaw_of(upright), mine)  # batched, as footprint_corners calls it
    m = Rotation.from_quat(xyzw).as_matrix()
    matrix_yaws = np.arctan2(m[:, 1, 0], m[:, 0, 0])
    np.testing.assert_array_equal(yaw_of(upright, rounding="atan2"), matrix_yaws)
    scalar = [yaw_of(q, rounding="atan2") for q in upright]
    np.testing.assert_array_equal(scalar, [math.atan2(r[1, 0], r[0, 0]) for r in m])
    np.testing.assert_allclose(mine, matrix_yaws, rtol=0, atol=5e-16)
    assert not np.array_equal(mine, matrix_yaws)  # why the rounding is kept


def test_yaw_of_shapes_and_misuse():
    for rounding in ("euler", "atan2"):
        assert isinstance(yaw_of((1.0, 0.0, 0.0, 0.0), rounding=rounding), float)
        assert yaw_of(np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)), rounding=rounding).shape == (3,)
    with pytest.raises(ValueError, match="rounding"):
        yaw_of((1.0, 0.0, 0.0, 0.0), rounding="zyx")  # type: ignore[arg-type]


def _tilted_plane_with_clutter(seed: int):
    rng = np.random.default_rng(seed)
    normal = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    basis = np.linalg.svd(normal[None, :])[2][1:]
    on_plane = rng.uniform(-1, 1, (4000, 2)) @ basis + 0.3 * normal
    on_plane += rng.normal(0, 0.003, (4000, 1)) * normal
    clutter = rng.uniform(-1, 1, (2500, 3))
    return np.concatenate([on_plane, clutter]), normal, -0.3


def test_ransac_plane_finds_the_dominant_plane_among_clutter():
    points, normal, offset = _tilted_plane_with_clutter(0)
    fit = ransac_plane(points, 0.01, seed=3)
    assert fit is not None
    sign = np.sign(fit.normal @ normal)
    assert np.degrees(np.arccos(min(1.0, sign * fit.normal @ normal))) < 0.5
    assert sign * fit.offset == pytest.approx(offset, abs=2e-3)
    assert len(np.intersect1d(fit.inliers, np.arange(4000))) >= 3950
    assert np.all(np.abs(points[fit.inliers] @ fit.normal + fit.offset) < 0.01)
    above, below = fit.facing(3.0 * normal[None]), fit.facing(-3.0 * normal[None])
    assert above.normal @ normal > 0 and below.normal @ normal < 0
    assert np.array_equal(above.inliers, fit.inliers) and above.offset == -below.offset


def test_ransac_plane_is_the_same_for_the_same_seed_and_refuses_degenerate_input():
    points, _, _ = _tilted_plane_with_clutter(1)
    a, b = ransac_plane(points, 0.01, seed=5), ransac_plane(points, 0.01, seed=5)
    assert a is not None and b is not None
    assert np.array_equal(a.normal, b.normal) and a.offset == b.offset
    assert np.array_equal(a.inliers, b.inliers)
    assert ransac_plane(points[:2], 0.01) is None
    assert ransac_plane(np.zeros((10, 3)), 0.01) is None
    assert ransac_plane(points, 0.0) is None
    line = np.c_[np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)]
    assert ransac_plane(line, 0.01) is None
