"""The SfM model as arrays (registered views, points, observations), robot masks projected
from the posed surface, multi-view voting of robot points, and free-space consistency."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import open3d as o3d
from scipy import ndimage

from services.core.geometry import Sim3, invert_rigid
from services.reconstruction.align.surface import Matrix4, PosedRobotSurface


@dataclass(eq=False)
class CameraView:
    """One registered SfM image: its camera (pycolmap), its pose sfm_from_camera (4x4, SfM
    frame) and the grid its masks live on: every `stride`-th pixel, so masks of big frames
    stay cheap (mask pixel (r, c) covers image pixels [r*stride, (r+1)*stride))."""

    image_id: int
    name: str
    camera: Any
    sfm_from_camera: Matrix4
    stride: int
    _rays: npt.NDArray[np.float64] | None = field(default=None, repr=False)

    @property
    def mask_shape(self) -> tuple[int, int]:
        return (
            math.ceil(self.camera.height / self.stride),
            math.ceil(self.camera.width / self.stride),
        )

    def pixel_rays(self) -> npt.NDArray[np.float64]:
        """Unit-depth ray directions (H' * W', 3) in the camera frame through the centre of
        each mask cell (COLMAP pixel convention; the camera's distortion is undone)."""
        if self._rays is None:
            h, w = self.mask_shape
            cols = (np.arange(w) + 0.5) * self.stride
            rows = (np.arange(h) + 0.5) * self.stride
            uv = np.stack(np.meshgrid(cols, rows), axis=-1).reshape(-1, 2)
            xy = np.asarray(self.camera.cam_from_img(uv), dtype=np.float64)
            self._rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        return self._rays


@dataclass(frozen=True)
class ModelObservations:
    """The SfM model flattened: registered views, the 3-D points (P, 3, SfM frame) with their
    ids, and every observation as (point index, view index, keypoint x, y in COLMAP pixels)."""

    views: tuple[CameraView, ...]
    point_ids: npt.NDArray[np.int64]
    xyz: npt.NDArray[np.float64]
    obs_point: npt.NDArray[np.int64]
    obs_view: npt.NDArray[np.int64]
    obs_xy: npt.NDArray[np.float64]

    @staticmethod
    def from_model(model, *, mask_max_side: int = 640) -> ModelObservations:
        views, pts, vidx, xys = [], [], [], []
        for image in sorted(model.images.values(), key=lambda im: im.name):
            if not image.has_pose:
                continue
            camera = model.cameras[image.camera_id]
            cam_from_world = image.cam_from_world
            rigid = cam_from_world() if callable(cam_from_world) else cam_from_world
            cam_from_sfm = np.eye(4)
            cam_from_sfm[:3, :] = np.asarray(rigid.matrix())
            stride = max(1, math.ceil(max(camera.width, camera.height) / mask_max_side))
            k = len(views)
            views.append(
                CameraView(image.image_id, image.name, camera, invert_rigid(cam_from_sfm), stride)
            )
            for p2d in image.points2D:
                if p2d.has_point3D():
                    pts.append(p2d.point3D_id)
                    vidx.append(k)
                    xys.append(p2d.xy)
        point_ids = np.array(sorted(model.points3D.keys()), dtype=np.int64)
        xyz = np.array([model.points3D[int(i)].xyz for i in point_ids]).reshape(-1, 3)
        obs_point = np.searchsorted(point_ids, np.asarray(pts, dtype=np.int64))
        return ModelObservations(
            views=tuple(views),
            point_ids=point_ids,
            xyz=xyz,
            obs_point=obs_point.astype(np.int64),
            obs_view=np.asarray(vidx, dtype=np.int64),
            obs_xy=np.asarray(xys, dtype=np.float64).reshape(-1, 2),
        )


# Any per-view mask source: view -> (H', W') bool on the view's mask grid.
MaskSource = Callable[[CameraView], npt.NDArray[np.bool_]]


def projected_robot_masks(
    surface: PosedRobotSurface, robot_from_sfm: Sim3, dilation_px: float
) -> MaskSource:
    """The default, network-free segmentation: the posed robot model projected into each
    view with the current estimate, grown by dilation_px image pixels to absorb its error."""

    def masks(view: CameraView) -> npt.NDArray[np.bool_]:
        mask = surface.silhouette(view, robot_from_sfm)
        radius = math.ceil(dilation_px / view.stride)
        if radius > 0:
            yy, xx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
            mask = ndimage.binary_dilation(mask, structure=xx**2 + yy**2 <= radius**2)
        return mask

    return masks


@dataclass(frozen=True)
class RobotPointVote:
    """Multi-view voting: per 3-D point, observations inside a robot mask and in total;
    `is_robot` where the inside share reaches vote_ratio with at least min_track_length
    observations."""

    inside: npt.NDArray[np.int64]
    total: npt.NDArray[np.int64]
    is_robot: npt.NDArray[np.bool_]


def vote_robot_points(
    observations: ModelObservations,
    masks: MaskSource,
    *,
    vote_ratio: float = 0.5,
    min_track_length: int = 2,
) -> RobotPointVote:
    """Which SfM points lie on the robot: each observation votes by whether its keypoint falls
    inside that view's robot mask; a point is robot when at least vote_ratio of its track
    does. Single-view leakage (a table point just beside the arm in one view) is outvoted."""
    inside_obs = np.zeros(len(observations.obs_point), dtype=bool)
    for k, view in enumerate(observations.views):
        sel = np.flatnonzero(observations.obs_view == k)
        if len(sel) == 0:
            continue
        mask = np.asarray(masks(view), dtype=bool)
        h, w = mask.shape
        # COLMAP pixel (x, y) lies in image pixel (floor(x), floor(y)).
        cols = np.clip((observations.obs_xy[sel, 0] // view.stride).astype(int), 0, w - 1)
        rows = np.clip((observations.obs_xy[sel, 1] // view.stride).astype(int), 0, h - 1)
        inside_obs[sel] = mask[rows, cols]
    n = len(observations.point_ids)
    total = np.bincount(observations.obs_point, minlength=n)
    inside = np.bincount(observations.obs_point, weights=inside_obs, minlength=n).astype(np.int64)
    is_robot = (total >= min_track_length) & (inside >= vote_ratio * np.maximum(total, 1))
    return RobotPointVote(inside=inside, total=total, is_robot=is_robot)


def count_seen_through(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    robot_from_sfm: Sim3,
    *,
    margin_m: float = 0.01,
) -> int:
    """Free-space consistency: how many observations see their 3-D point through the posed
    robot (the ray from the camera centre hits the robot more than margin_m meters before
    the point) when the model is placed in the robot frame by robot_from_sfm."""
    centres = np.array([v.sfm_from_camera[:3, 3] for v in observations.views]).reshape(-1, 3)
    origin = robot_from_sfm.apply(centres)[observations.obs_view]
    target = robot_from_sfm.apply(observations.xyz)[observations.obs_point]
    ray = target - origin
    length = np.linalg.norm(ray, axis=1)
    rays = np.concatenate([origin, ray / np.maximum(length, 1e-12)[:, None]], axis=1)
    hit = surface.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    return int((hit < length - margin_m).sum())


@dataclass(frozen=True)
class RobotVisibility:
    """Where the posed robot, placed by an estimate, falls in the registered frames.
    frames_in_view: frames whose grid it covers in at least min_cells cells; inside: SfM
    observations whose keypoint falls on it; seen_through: of those, the ones whose 3-D point
    lies behind the robot (the frame shows the scene where the robot should stand)."""

    frames: int
    frames_in_view: int
    inside: int
    seen_through: int

    @property
    def in_view(self) -> bool:
        """The robot projects into at least half the frames."""
        return self.frames > 0 and 2 * self.frames_in_view >= self.frames

    @property
    def seen_through_fraction(self) -> float:
        return self.seen_through / self.inside if self.inside else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "frames_in_view": self.frames_in_view,
            "inside": self.inside,
            "seen_through": self.seen_through,
            "seen_through_fraction": self.seen_through_fraction,
        }


def robot_visibility(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    robot_from_sfm: Sim3,
    *,
    min_cells: int = 50,
    margin_m: float = 0.02,
) -> RobotVisibility:
    """Is the robot in the frames under robot_from_sfm? Its projection per frame (frames in
    view), and the observations on it that see their point more than margin_m meters behind
    the robot's surface: few when the robot was filmed (its own points, boundary leaks), most
    when the video missed it (the table where it should stand)."""
    in_view, inside = 0, np.zeros(len(observations.obs_point), dtype=bool)
    for k, view in enumerate(observations.views):
        mask = surface.silhouette(view, robot_from_sfm)
        if int(mask.sum()) >= min_cells:
            in_view += 1
        sel = np.flatnonzero(observations.obs_view == k)
        if len(sel) == 0:
            continue
        h, w = mask.shape
        cols = np.clip((observations.obs_xy[sel, 0] // view.stride).astype(int), 0, w - 1)
        rows = np.clip((observations.obs_xy[sel, 1] // view.stride).astype(int), 0, h - 1)
        inside[sel] = mask[rows, cols]
    picked = np.flatnonzero(inside)
    seen_through = 0
    if len(picked):
        centres = np.array([v.sfm_from_camera[:3, 3] for v in observations.views]).reshape(-1, 3)
        origin = robot_from_sfm.apply(centres)[observations.obs_view[picked]]
        target = robot_from_sfm.apply(observations.xyz)[observations.obs_point[picked]]
        ray = target - origin
        length = np.linalg.norm(ray, axis=1)
        rays = np.concatenate([origin, ray / np.maximum(length, 1e-12)[:, None]], axis=1)
        hit = surface.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        seen_through = int((hit < length - margin_m).sum())
    return RobotVisibility(len(observations.views), in_view, len(picked), seen_through)
