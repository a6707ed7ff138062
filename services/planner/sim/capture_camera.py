"""Camera geometry for synthetic captures: poses as 4x4 matrices (OpenCV camera axes: x right,
y down, z forward), OpenGL view/projection matrices built exactly from pinhole intrinsics,
pinhole projection, and the seeded hand-held orbit a person films a workspace with."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from services.core.manifest import Intrinsics, Pose

Matrix4 = npt.NDArray[np.float64]

# OpenCV camera axes -> OpenGL camera axes (y up, looking down -z).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])

# Measured on pybullet 3.2.7's TinyRenderer: with the textbook OpenGL projection, pixel column
# i is sampled at continuous x = i (no half-pixel offset) and image row r holds window row
# H - 1 - r, i.e. one row off. Shifting cy by this much makes the rendered pixel (u, v) the
# OpenCV projection fx*X/Z + cx, fy*Y/Z + cy with pixel centres at integer coordinates.
_TINY_RENDERER_ROW_SHIFT = 1.0


def pose_matrix(position, orientation_wxyz=(1.0, 0.0, 0.0, 0.0)) -> Matrix4:
    """4x4 rigid transform from a position (meters) and a unit quaternion (w, x, y, z)."""
    w, x, y, z = orientation_wxyz
    out = np.eye(4)
    out[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    out[:3, 3] = position
    return out


def matrix_to_pose(matrix: Matrix4) -> Pose:
    """The manifest Pose (meters, wxyz with w >= 0) of a 4x4 rigid transform."""
    x, y, z, w = Rotation.from_matrix(matrix[:3, :3]).as_quat()
    q = np.array([w, x, y, z])
    if q[0] < 0:
        q = -q
    q /= np.linalg.norm(q)
    return Pose(
        position=tuple(float(round(v, 6)) for v in matrix[:3, 3]),
        orientation_wxyz=tuple(float(round(v, 8)) for v in q),
    )


def pose_to_matrix(pose: Pose) -> Matrix4:
    return pose_matrix(pose.position, pose.orientation_wxyz)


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


def phone_intrinsics(rng: np.random.Generator, width: int, height: int) -> Intrinsics:
    """A phone-like camera (about 60-66 degrees horizontal field of view, square pixels, the
    principal point a few pixels off centre) for a (width, height) video."""
    fx = float(width * rng.uniform(0.78, 0.88))
    return Intrinsics(
        width=width,
        height=height,
        fx=round(fx, 3),
        fy=round(fx * (1 + rng.uniform(-0.002, 0.002)), 3),
        cx=round((width - 1) / 2 + rng.uniform(-0.01, 0.01) * width, 3),
        cy=round((height - 1) / 2 + rng.uniform(-0.01, 0.01) * height, 3),
    )


@dataclass(frozen=True)
class _Wobble:
    """Sum of a few sinusoids: smooth, bounded, seeded."""

    amplitudes: npt.NDArray[np.float64]  # (K, D)
    frequencies_hz: npt.NDArray[np.float64]  # (K, D)
    phases: npt.NDArray[np.float64]  # (K, D)

    @staticmethod
    def draw(rng: np.random.Generator, dims: int, amplitude: float, f_lo: float, f_hi: float):
        k = 3
        return _Wobble(
            amplitudes=amplitude * rng.uniform(0.4, 1.0, (k, dims)) / k,
            frequencies_hz=rng.uniform(f_lo, f_hi, (k, dims)),
            phases=rng.uniform(0, 2 * math.pi, (k, dims)),
        )

    def __call__(self, t: float) -> npt.NDArray[np.float64]:
        return (self.amplitudes * np.sin(2 * math.pi * self.frequencies_hz * t + self.phases)).sum(
            0
        )


@dataclass(frozen=True)
class HandHeldOrbit:
    """A person walking an arc around the workspace with a phone: azimuth sweeps `arc_rad`
    around `centre` with eased start and stop, distance and elevation drift slowly, and the
    hand adds slow sway and faster tremor to the position, aim and roll. Robot base frame,
    meters; `pose_at(t)` gives camera-to-base (OpenCV axes) at t seconds."""

    centre: tuple[float, float, float]
    aim: tuple[float, float, float]
    duration_s: float
    azimuth_start_rad: float
    arc_rad: float
    distance_m: tuple[float, float]
    elevation_rad: tuple[float, float]
    distance_wobble: _Wobble
    elevation_wobble: _Wobble
    sway: _Wobble
    tremor: _Wobble
    aim_wobble: _Wobble
    roll_wobble: _Wobble

    @staticmethod
    def draw(
        rng: np.random.Generator,
        *,
        centre,
        aim,
        duration_s: float,
        facing_rad: float = 0.0,
        distance_m: tuple[float, float] = (0.9, 1.4),
    ) -> HandHeldOrbit:
        """A seeded orbit of 240-300 degrees centred on the direction `facing_rad` (radians,
        about +z from +x of the frame) at 3-D distances within `distance_m` of `centre`."""
        arc = math.radians(rng.uniform(240, 300))
        direction = 1.0 if rng.random() < 0.5 else -1.0
        middle = facing_rad + math.radians(rng.uniform(-15, 15))
        return HandHeldOrbit(
            centre=tuple(float(v) for v in centre),
            aim=tuple(float(v) for v in aim),
            duration_s=duration_s,
            azimuth_start_rad=middle - direction * arc / 2,
            arc_rad=direction * arc,
            distance_m=distance_m,
            elevation_rad=(math.radians(24), math.radians(46)),
            distance_wobble=_Wobble.draw(rng, 1, 1.0, 0.05, 0.25),
            elevation_wobble=_Wobble.draw(rng, 1, 1.0, 0.05, 0.3),
            sway=_Wobble.draw(rng, 3, 0.02, 0.2, 0.8),
            tremor=_Wobble.draw(rng, 3, 0.003, 2.0, 6.0),
            aim_wobble=_Wobble.draw(rng, 3, 0.04, 0.1, 0.6),
            roll_wobble=_Wobble.draw(rng, 1, math.radians(4), 0.1, 0.7),
        )

    def pose_at(self, t: float) -> Matrix4:
        s = min(max(t / self.duration_s, 0.0), 1.0)
        eased = 0.75 * s + 0.25 * (0.5 - 0.5 * math.cos(math.pi * s))
        azimuth = self.azimuth_start_rad + self.arc_rad * eased
        d_lo, d_hi = self.distance_m
        e_lo, e_hi = self.elevation_rad
        # The wobbles are sums of sinusoids bounded by about 1; map to the ranges smoothly.
        distance = d_lo + (d_hi - d_lo) * (0.5 + 0.5 * math.tanh(1.5 * self.distance_wobble(t)[0]))
        elevation = e_lo + (e_hi - e_lo) * (
            0.5 + 0.5 * math.tanh(1.5 * self.elevation_wobble(t)[0])
        )
        c = np.asarray(self.centre)
        offset = distance * np.array(
            [
                math.cos(elevation) * math.cos(azimuth),
                math.cos(elevation) * math.sin(azimuth),
                math.sin(elevation),
            ]
        )
        eye = c + offset + self.sway(t) + self.tremor(t)
        target = np.asarray(self.aim) + self.aim_wobble(t)
        return look_at(eye, target, roll_rad=float(self.roll_wobble(t)[0]))
