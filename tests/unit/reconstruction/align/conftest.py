"""Factories shared by the alignment tests: an L-shaped stand-in robot surface, a synthetic SfM
model of it on a floor seen from a ring of cameras, simulated deployment stills, manifests."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from services.core.geometry import Sim3
from services.reconstruction.align.anchor import (
    StillRegistration,
)
from services.reconstruction.align.observations import (
    CameraView,
    ModelObservations,
)
from services.reconstruction.align.surface import PosedRobotSurface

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


def make_observations(
    surface: PosedRobotSurface,
    rng: np.random.Generator,
    *,
    size: tuple[int, int] = (160, 120),
    robot_filmed: bool = True,
):
    """A synthetic 'SfM model': points on the robot and on a floor around it (robot frame),
    eight cameras on a ring (`size` pixels, focal 0.875 x the width), every point observed
    where it projects and is not hidden by the robot; robot_filmed=False: a video that
    missed the robot (no robot points, the floor seen where it stands). Returns
    (ModelObservations in the SfM frame, is_robot (P,))."""
    import open3d as o3d
    import pycolmap

    robot_pts = surface.sample(500 if robot_filmed else 0, rng)
    floor = np.c_[rng.uniform(-0.6, 0.9, 1500), rng.uniform(-0.7, 0.7, 1500), np.zeros(1500)]
    floor = floor[np.hypot(floor[:, 0], floor[:, 1]) > 0.1]
    world = np.concatenate([robot_pts, floor])
    is_robot = np.r_[np.ones(len(robot_pts), bool), np.zeros(len(floor), bool)]
    width, height = size
    focal = 0.875 * width
    camera = pycolmap.Camera(
        model="PINHOLE", width=width, height=height, params=[focal, focal, width / 2, height / 2]
    )
    views, obs_point, obs_view, obs_xy = [], [], [], []
    for k, azimuth in enumerate(np.linspace(0, 2 * np.pi, 8, endpoint=False)):
        eye = np.array([0.2 + 1.3 * np.cos(azimuth), 1.3 * np.sin(azimuth), 0.9])
        robot_from_cam = look_at(eye, (0.15, 0.0, 0.25))
        cam_pts = (world - eye) @ robot_from_cam[:3, :3]
        uv = cam_pts[:, :2] / cam_pts[:, 2:3] * focal + [width / 2, height / 2]
        inside = (cam_pts[:, 2] > 0) & (uv >= 0).all(1) & (uv < [width, height]).all(1)
        dirs = world - eye
        depth = np.linalg.norm(dirs, axis=1)
        rays = np.c_[np.broadcast_to(eye, dirs.shape), dirs / depth[:, None]].astype(np.float32)
        hit = surface.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        seen = inside & (hit >= depth - 2e-3) if robot_filmed else inside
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
