"""Pure camera maths: manifest Poses <-> 4x4 matrices (OpenCV camera axes: x right, y down,
z forward), look-at, the pinhole matrix K and projection, and OpenGL view/projection matrices
built exactly from pinhole intrinsics (pybullet's renderer takes those)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from services.core.geometry import pose_matrix, rotation_to_wxyz
from services.core.manifest import Intrinsics, Pose

Matrix4 = npt.NDArray[np.float64]

# OpenCV camera axes -> OpenGL camera axes (y up, looking down -z).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])

# Measured on pybullet 3.2.7's TinyRenderer: with the textbook OpenGL projection, pixel column
# i is sampled at continuous x = i (no half-pixel offset) and image row r holds window row
# H - 1 - r, i.e. one row off. Shifting cy by this much makes the rendered pixel (u, v) the
# OpenCV projection fx*X/Z + cx, fy*Y/Z + cy with pixel centres at integer coordinates.
_TINY_RENDERER_ROW_SHIFT = 1.0


def matrix_to_pose(matrix: Matrix4) -> Pose:
    """The manifest Pose (meters, wxyz with w >= 0) of a 4x4 rigid transform."""
    q = np.array(rotation_to_wxyz(matrix[:3, :3]))
    q /= np.linalg.norm(q)
    return Pose(
        position=tuple(float(round(v, 6)) for v in matrix[:3, 3]),
        orientation_wxyz=tuple(float(round(v, 8)) for v in q),
    )


def pose_to_matrix(pose: Pose) -> Matrix4:
    """The 4x4 rigid transform of a manifest Pose (scipy's rounding: the capture generator and
    the pybullet world were built on it, see services.core.geometry.Rounding)."""
    return pose_matrix(pose.position, pose.orientation_wxyz, rounding="scipy")


def look_at(eye, target, *, up=(0.0, 0.0, 1.0), roll_rad: float = 0.0) -> Matrix4:
    """Camera-to-frame pose (OpenCV axes) of a camera at `eye` whose optical axis passes
    through `target`, with image-up as close to `up` as possible, then rolled by `roll_rad`."""
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-6:  # looking straight along `up`
        right = np.cross(forward, [1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward], axis=1)
    if roll_rad:
        rot = rot @ Rotation.from_rotvec([0.0, 0.0, roll_rad]).as_matrix()
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = eye
    return out


def camera_matrix(intrinsics: Intrinsics) -> npt.NDArray[np.float64]:
    """The 3x3 pinhole matrix K (pixels, OpenCV convention: pixel centres at integers)."""
    return np.array(
        [[intrinsics.fx, 0.0, intrinsics.cx], [0.0, intrinsics.fy, intrinsics.cy], [0, 0, 1]]
    )


def gl_projection(intrinsics: Intrinsics, *, near: float = 0.02, far: float = 20.0) -> list[float]:
    """pybullet projectionMatrix (16 floats, column-major) rendering exactly `intrinsics`."""
    w, h = intrinsics.width, intrinsics.height
    fx, fy, cx = intrinsics.fx, intrinsics.fy, intrinsics.cx
    cy = intrinsics.cy + _TINY_RENDERER_ROW_SHIFT
    proj = np.array(
        [
            [2 * fx / w, 0.0, 1 - 2 * cx / w, 0.0],
            [0.0, 2 * fy / h, 2 * cy / h - 1, 0.0],
            [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )
    return proj.T.reshape(-1).tolist()


def gl_view(world_from_camera: Matrix4) -> list[float]:
    """pybullet viewMatrix (16 floats, column-major) of a camera whose pose in the world is
    `world_from_camera` (OpenCV axes)."""
    view = _CV_TO_GL @ np.linalg.inv(world_from_camera)
    return view.T.reshape(-1).tolist()


def project_points(
    points: npt.ArrayLike, intrinsics: Intrinsics, frame_from_camera: Matrix4
) -> npt.NDArray[np.float64]:
    """Pixels (N, 2) of 3-D points (N, 3) given in the frame the camera pose is expressed in;
    points behind the camera come back as NaN."""
    pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
    cam = (np.linalg.inv(frame_from_camera) @ np.c_[pts, np.ones(len(pts))].T)[:3].T
    uv = (camera_matrix(intrinsics) @ cam.T).T
    out = uv[:, :2] / uv[:, 2:3]
    out[cam[:, 2] <= 0] = np.nan
    return out
