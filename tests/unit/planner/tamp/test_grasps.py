"""Unit tests of the TAMP sampling streams: antipodal and top-down grasps
(services/planner/tamp/grasps.py) and placements and region poses
(services/planner/tamp/placements.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from services.core.manifest import Region
from services.core.scene import SceneObject
from services.planner.tamp.grasps import sample_antipodal_grasps, top_down_grasps
from services.planner.tamp.placements import sample_placements, sample_region_poses
from services.planner.taskspec.vocabulary import body

MU = 0.5


def make_mesh(kind: str) -> trimesh.Trimesh:
    if kind == "box":
        return trimesh.creation.box((0.04, 0.05, 0.06))
    return trimesh.creation.cylinder(radius=0.03, height=0.1, sections=48)


def surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """|signed distance| of points to a convex mesh (max over face planes)."""
    offsets = points[:, None, :] - mesh.triangles_center[None]
    return np.abs(np.max(np.einsum("pfk,fk->pf", offsets, mesh.face_normals), axis=1))


@pytest.mark.parametrize("kind", ["box", "cylinder"])
def test_antipodal_pairs(kind):
    mesh = make_mesh(kind)
    grasps = sample_antipodal_grasps(
        mesh, n=200, rng=np.random.default_rng(3), max_width_m=0.08, friction_coef=MU
    )
    assert len(grasps) > 100
    p1, p2 = grasps.contacts[:, 0], grasps.contacts[:, 1]
    n1, n2 = grasps.normals[:, 0], grasps.normals[:, 1]
    assert surface_distance(mesh, np.concatenate([p1, p2])).max() < 1e-4
    axis = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1, keepdims=True)
    cos_cone = math.cos(math.atan(MU)) - 1e-9
    assert np.all(np.einsum("ij,ij->i", -n1, axis) >= cos_cone)
    assert np.all(np.einsum("ij,ij->i", n2, axis) >= cos_cone)
    assert np.all(grasps.widths <= 0.08)
    np.testing.assert_allclose(grasps.widths, np.linalg.norm(p2 - p1, axis=1), atol=1e-12)
    # TCP at the midpoint, y along the closing axis, z (approach) perpendicular to it.
    rot = grasps.rotation_matrices()
    np.testing.assert_allclose(grasps.positions, (p1 + p2) / 2, atol=1e-12)
    np.testing.assert_allclose(rot[:, :, 1], axis, atol=1e-9)
    assert np.abs(np.einsum("ij,ij->i", rot[:, :, 2], axis)).max() < 1e-9
    assert np.all((grasps.scores >= 0) & (grasps.scores <= 1))


def test_width_limit_drops_wide_pairs():
    mesh = make_mesh("cylinder")  # 0.06 across, 0.10 tall
    narrow = sample_antipodal_grasps(mesh, n=200, rng=np.random.default_rng(0), max_width_m=0.05)
    assert len(narrow) == 0 and narrow.contacts.shape == (0, 2, 3)
    wide = sample_antipodal_grasps(mesh, n=200, rng=np.random.default_rng(0), max_width_m=0.2)
    assert wide.widths.max() > 0.09  # cap-to-cap pairs appear once the jaw is wide enough


def test_antipodal_deterministic():
    mesh = make_mesh("box")
    a = sample_antipodal_grasps(mesh, n=50, rng=np.random.default_rng(7), max_width_m=0.08)
    b = sample_antipodal_grasps(mesh, n=50, rng=np.random.default_rng(7), max_width_m=0.08)
    c = sample_antipodal_grasps(mesh, n=50, rng=np.random.default_rng(8), max_width_m=0.08)
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.orientations_wxyz, b.orientations_wxyz)
    assert not np.array_equal(a.positions, c.positions)


def test_top_down_grasps_point_down():
    grasps = top_down_grasps((0.04, 0.05, 0.04), 8, max_width_m=0.08)
    assert len(grasps) == 8
    rot = grasps.rotation_matrices()
    upright_yawed = Rotation.from_euler("z", 0.7).as_matrix()  # any yaw keeps it upright
    approach_world = np.einsum("ij,njk->nik", upright_yawed, rot)[:, :, 2]
    np.testing.assert_allclose(approach_world, np.tile([0, 0, -1.0], (8, 1)), atol=1e-12)
    assert np.abs(rot[:, 2, 1]).max() < 1e-12  # closing axis horizontal
    np.testing.assert_allclose(grasps.widths[0], 0.04)
    assert np.all(grasps.positions[:, 2] < 0.02)  # below the top face
    assert len(top_down_grasps((0.2, 0.2, 0.05), 8, max_width_m=0.08)) == 0


@pytest.mark.parametrize("kind", ["on", "in"])
def test_placements_inside_and_at_height(kind):
    target = body((0.5, -0.1, 0.03), (0.16, 0.12, 0.06), (math.cos(0.3), 0, 0, math.sin(0.3)))
    obj = np.array([0.04, 0.06, 0.05])
    poses = sample_placements(
        obj, target, n=100, rng=np.random.default_rng(1), kind=kind, margin_m=0.01
    )
    assert len(poses) == 100
    # Every corner of the object's footprint inside the target's footprint minus margin.
    t_yaw = 0.6
    t_rot = Rotation.from_euler("z", t_yaw).as_matrix()[:2, :2]
    corners = np.array([[sx * obj[0] / 2, sy * obj[1] / 2] for sx in (-1, 1) for sy in (-1, 1)])
    for pos, yaw in zip(poses.positions, poses.yaws(), strict=True):
        rot = Rotation.from_euler("z", yaw).as_matrix()[:2, :2]
        world = pos[:2] + corners @ rot.T
        local = (world - target.position[:2]) @ t_rot
        assert np.all(np.abs(local) <= np.array([0.08, 0.06]) - 0.01 + 1e-9)
    bottom = 0.06 if kind == "on" else 0.0 + 0.01
    np.testing.assert_allclose(poses.positions[:, 2], bottom + obj[2] / 2)
    again = sample_placements(
        obj, target, n=100, rng=np.random.default_rng(1), kind=kind, margin_m=0.01
    )
    np.testing.assert_array_equal(poses.positions, again.positions)


def test_placement_that_cannot_fit_is_empty():
    plate = body((0.5, 0.0, 0.01), (0.1, 0.1, 0.02))
    poses = sample_placements((0.3, 0.3, 0.05), plate, n=10, rng=np.random.default_rng(0))
    assert len(poses) == 0 and poses.positions.shape == (0, 3)


def test_region_poses_keep_height_and_tilt():
    tilt = Rotation.from_euler("ZYX", [0.4, 0.0, math.pi / 2])  # lying on its side
    x, y, z, w = tilt.as_quat()
    banana = SceneObject(
        name="banana",
        asset="banana",
        size_m=(0.18, 0.048, 0.031),
        initial_pose={"position": (0.4, 0.1, 0.0155), "orientation_wxyz": (w, x, y, z)},
    )
    region = Region(x=(0.35, 0.55), y=(0.05, 0.25), yaw=(-1.0, 1.0))
    poses = sample_region_poses(banana, region, 50, np.random.default_rng(2))
    assert np.all((poses.positions[:, 0] >= 0.35) & (poses.positions[:, 0] <= 0.55))
    assert np.all((poses.positions[:, 1] >= 0.05) & (poses.positions[:, 1] <= 0.25))
    np.testing.assert_allclose(poses.positions[:, 2], 0.0155)
    rots = Rotation.from_quat(poses.orientations_wxyz[:, [1, 2, 3, 0]])
    euler = rots.as_euler("ZYX")
    assert np.all((euler[:, 0] >= -1.0) & (euler[:, 0] <= 1.0))
    np.testing.assert_allclose(euler[:, 2], math.pi / 2, atol=1e-9)
    again = sample_region_poses(banana, region, 50, np.random.default_rng(2))
    np.testing.assert_array_equal(poses.orientations_wxyz, again.orientations_wxyz)
