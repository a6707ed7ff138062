"""Pinhole camera model of the renderer: intrinsics in pixels, pose as world_from_camera with
OpenCV axes (x right, y down, z forward), pixel centres at integer coordinates."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from services.core.camera import look_at
from services.renderer.gaussians import rotation_of


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera.

    fx, fy, cx, cy: intrinsics in pixels; a camera-frame point (X, Y, Z) lands on
    u = fx * X / Z + cx, v = fy * Y / Z + cy, where pixel (column i, row j) has its centre
    at (u, v) = (i, j).  width, height: image size in pixels.  world_from_camera: 4x4 rigid
    pose of the camera in the world frame (meters), OpenCV axes.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    world_from_camera: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"Camera.{name} must be a positive focal length in pixels")
        if not (np.isfinite(self.cx) and np.isfinite(self.cy)):
            raise ValueError("Camera.cx and Camera.cy must be finite")
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value <= 0:
                raise ValueError(f"Camera.{name} must be a positive integer, got {value}")
            object.__setattr__(self, name, int(value))
        pose = np.array(self.world_from_camera, dtype=np.float64)
        rotation_of(pose, what="Camera.world_from_camera")
        pose.setflags(write=False)
        object.__setattr__(self, "world_from_camera", pose)

    @classmethod
    def look_at(
        cls,
        eye: npt.ArrayLike,
        target: npt.ArrayLike,
        *,
        up: npt.ArrayLike = (0.0, 0.0, 1.0),
        width: int,
        height: int,
        fx: float,
        fy: float | None = None,
    ) -> Camera:
        """A camera at `eye` looking at `target` (world meters), image 'up' towards `up`,
        principal point at the image centre."""
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
        forward = target - eye
        if np.linalg.norm(forward) < 1e-12:
            raise ValueError("look_at: eye and target coincide")
        if np.linalg.norm(np.cross(forward / np.linalg.norm(forward), up)) < 1e-9:
            raise ValueError("look_at: up is parallel to the viewing direction")
        return cls(
            fx=fx,
            fy=fx if fy is None else fy,
            cx=(width - 1) / 2.0,
            cy=(height - 1) / 2.0,
            width=width,
            height=height,
            world_from_camera=look_at(eye, target, up=up),
        )

    @property
    def camera_from_world(self) -> np.ndarray:
        """4x4 rigid transform taking world points (meters) into the camera frame."""
        r = self.world_from_camera[:3, :3]
        t = self.world_from_camera[:3, 3]
        out = np.eye(4)
        out[:3, :3] = r.T
        out[:3, 3] = -r.T @ t
        return out

    @property
    def position(self) -> np.ndarray:
        """Camera centre in world meters (3,)."""
        return self.world_from_camera[:3, 3].copy()

    @property
    def intrinsics(self) -> np.ndarray:
        """3x3 K matrix in this class's integer-pixel-centre convention."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N, 3) meters -> (pixels (N, 2) as (u, v), depth (N,) meters
        along the optical axis). Points with depth <= 0 get NaN pixels."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {p.shape}")
        cam = p @ self.camera_from_world[:3, :3].T + self.camera_from_world[:3, 3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * cam[:, 0] / z + self.cx, self.fy * cam[:, 1] / z + self.cy], 1)
        uv[z <= 0] = np.nan
        return uv, z

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera resampled to width x height pixels (same field of view).

        With integer pixel centres, u' + 0.5 = (u + 0.5) * width' / width."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
        )

    def with_pose(self, world_from_camera: npt.ArrayLike) -> Camera:
        """The same intrinsics at another 4x4 world_from_camera pose."""
        return replace(self, world_from_camera=np.asarray(world_from_camera, dtype=np.float64))
