"""The robot's visual surface at one joint configuration (FK-posed link meshes, robot base
frame): closest-point, sampling, ray and silhouette queries through open3d's Embree scene."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import open3d as o3d
import torch
import trimesh

from services.core.geometry import Sim3, pose_matrix
from services.core.manifest import WorkspaceManifest
from services.robots import get_robot, robot_link_meshes
from services.robots.kinematics import RobotKinematics

Matrix4 = npt.NDArray[np.float64]


class MaskGrid(Protocol):
    """What a silhouette is computed on (observations.CameraView): the camera's pose in the
    SfM frame, the mask grid's shape and one unit-depth ray per grid cell (camera frame)."""

    sfm_from_camera: Matrix4

    @property
    def mask_shape(self) -> tuple[int, int]: ...

    def pixel_rays(self) -> npt.NDArray[np.float64]: ...


@dataclass(eq=False)
class PosedRobotSurface:
    """The robot's visual surface at one joint configuration as a triangle mesh in the robot
    base frame (meters): vertices (V, 3), faces (F, 3). Answers closest-point and ray queries
    (open3d's Embree raycasting scene, built on first use)."""

    vertices: npt.NDArray[np.float64]
    faces: npt.NDArray[np.int64]
    _scene: Any = field(default=None, repr=False)

    @staticmethod
    def from_robot(config, joint_positions: Sequence[float], base_pose: Matrix4 | None = None):
        """Every link's visual mesh (URDF order, robot_link_meshes) posed by batched FK
        (RobotKinematics, gripper open) at `joint_positions` (radians), then by `base_pose`
        (the base link's pose in the robot base frame, 4x4; identity by default)."""
        q = torch.tensor([list(joint_positions)], dtype=torch.float64)
        links = RobotKinematics(config).link_poses(q)
        base = np.eye(4) if base_pose is None else np.asarray(base_pose, dtype=np.float64)
        vertices, faces, offset = [], [], 0
        for part in robot_link_meshes(config):
            mesh = trimesh.load(part.path, force="mesh", process=False)
            v = np.asarray(mesh.vertices, dtype=np.float64) * np.asarray(part.scale)
            pose = base @ links[part.link][0].numpy() @ part.link_T_visual
            vertices.append(v @ pose[:3, :3].T + pose[:3, 3])
            faces.append(np.asarray(mesh.faces, dtype=np.int64) + offset)
            offset += len(v)
        return PosedRobotSurface(np.concatenate(vertices), np.concatenate(faces))

    @staticmethod
    def from_manifest(manifest: WorkspaceManifest, robot=None) -> PosedRobotSurface:
        """The manifest's robot at its capture joints and base pose."""
        config = robot or get_robot(manifest.robot.name)
        base = manifest.robot.base_pose
        return PosedRobotSurface.from_robot(
            config,
            manifest.robot.capture_joint_positions,
            pose_matrix(base.position, base.orientation_wxyz),
        )

    @property
    def scene(self):
        if self._scene is None:
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(self.vertices.astype(np.float32)),
                o3d.core.Tensor(self.faces.astype(np.uint32)),
            )
            self._scene = scene
        return self._scene

    @property
    def reach_m(self) -> float:
        """The farthest surface point from the robot base origin (meters, robot frame): the
        lever arm over which a scale error shows (see gates.cross_check_uncertainty)."""
        return float(np.linalg.norm(self.vertices, axis=1).max())

    def closest_points(
        self, points: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(closest surface points (N, 3), distances (N,)) for points (N, 3), robot frame."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros((0, 3)), np.zeros(0)
        # Embree works in float32: about 0.1 um at the robot's 1 m scale, far below SfM noise.
        answer = self.scene.compute_closest_points(o3d.core.Tensor(p.astype(np.float32)))
        closest = answer["points"].numpy().astype(np.float64)
        return closest, np.linalg.norm(closest - p, axis=1)

    def sample(self, n: int, rng: np.random.Generator) -> npt.NDArray[np.float64]:
        """n points uniformly on the surface (area-weighted), robot frame."""
        tri = self.vertices[self.faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        pick = rng.choice(len(tri), size=n, p=area / area.sum())
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        t = tri[pick]
        return (
            (1 - s)[:, None] * t[:, 0]
            + (s * (1 - r2))[:, None] * t[:, 1]
            + (s * r2)[:, None] * t[:, 2]
        )

    def silhouette(self, view: MaskGrid, robot_from_sfm: Sim3) -> npt.NDArray[np.bool_]:
        """Where the surface covers view's image (H, W bool) when the SfM camera is placed in
        the robot frame by robot_from_sfm (the mask a projection of the posed model gives)."""
        robot_from_cam = robot_from_sfm.apply_to_pose(view.sfm_from_camera)
        dirs = view.pixel_rays() @ robot_from_cam[:3, :3].T
        origins = np.broadcast_to(robot_from_cam[:3, 3], dirs.shape)
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        hits = self.scene.test_occlusions(o3d.core.Tensor(rays), tfar=1e3).numpy()
        return hits.reshape(view.mask_shape)
