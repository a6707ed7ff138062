"""The FK-posed robot surface matches the robot pybullet renders."""

from __future__ import annotations

import numpy as np
import pytest

from services.reconstruction.align.surface import PosedRobotSurface
from services.robots import get_robot
from tests.unit.reconstruction.align.conftest import make_manifest

pytest.importorskip("open3d")


def test_fk_posed_surface_matches_the_robot_pybullet_renders():
    pytest.importorskip("pybullet")
    import trimesh

    from services.core.geometry import pose_matrix
    from services.synthetic.world import posed_robot_mesh

    # xarm7: its meshes load in well under a second (the Panda's take about 10 s).
    joints = [0.2, 0.1, -0.1, 1.1, 0.1, 1.2, 0.3]
    manifest = make_manifest("xarm7", joints)
    base = pose_matrix(manifest.robot.base_pose.position, (1, 0, 0, 0))
    surface = PosedRobotSurface.from_manifest(manifest)
    reference = posed_robot_mesh(get_robot("xarm7"), joints, base)
    samples, _ = trimesh.sample.sample_surface(reference, 3000, seed=0)
    _, distance = surface.closest_points(samples)
    assert np.quantile(distance, 0.99) < 1e-4
