"""Scene-to-robot alignment. The robot-appearance method (paper): FK-posed robot surface, robot
points found by multi-view mask voting over SfM tracks, FPFH + RANSAC when no estimate exists,
scaled trimmed ICP; and align_scene_to_robot, which cross-checks it with anchoring and gates."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from services.core.geometry import (
    Sim3,
    Sim3Error,
    invert_rigid,
    pose_from_wxyz,
    sim3_error,
    umeyama,
)
from services.core.manifest import WorkspaceManifest

Matrix4 = npt.NDArray[np.float64]
RobotAlignStatus = Literal[
    "ok", "no_initial_estimate", "too_few_robot_points", "coarse_failed", "icp_failed"
]


# --- the posed robot ---------------------------------------------------------------------------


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
        import torch
        import trimesh

        from services.robots import robot_link_meshes
        from services.robots.kinematics import RobotKinematics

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
        from services.robots import get_robot

        config = robot or get_robot(manifest.robot.name)
        base = manifest.robot.base_pose
        return PosedRobotSurface.from_robot(
            config,
            manifest.robot.capture_joint_positions,
            pose_from_wxyz(base.position, base.orientation_wxyz),
        )

    @property
    def scene(self):
        if self._scene is None:
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(self.vertices.astype(np.float32)),
                o3d.core.Tensor(self.faces.astype(np.uint32)),
            )
            self._scene = scene
        return self._scene

    def closest_points(
        self, points: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(closest surface points (N, 3), distances (N,)) for points (N, 3), robot frame."""
        import open3d as o3d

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

    def silhouette(self, view: CameraView, robot_from_sfm: Sim3) -> npt.NDArray[np.bool_]:
        """Where the surface covers view's image (H, W bool) when the SfM camera is placed in
        the robot frame by robot_from_sfm (the mask a projection of the posed model gives)."""
        import open3d as o3d

        robot_from_cam = robot_from_sfm.apply_to_pose(view.sfm_from_camera)
        dirs = view.pixel_rays() @ robot_from_cam[:3, :3].T
        origins = np.broadcast_to(robot_from_cam[:3, 3], dirs.shape)
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        hits = self.scene.test_occlusions(o3d.core.Tensor(rays), tfar=1e3).numpy()
        return hits.reshape(view.mask_shape)


# --- the SfM model as arrays -------------------------------------------------------------------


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
    from scipy import ndimage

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


# --- registration --------------------------------------------------------------------------------


@dataclass(frozen=True)
class RobotAlignParams:
    """The robot-appearance method's settings (meters in the robot base frame, pixels).

    mask_dilation_px: projected robot masks grow by this much (absorbs the initial error).
    mask_max_side: masks are computed on a grid of at most this many cells per side.
    vote_ratio / min_track_length: multi-view voting (see vote_robot_points).
    min_robot_points: fewer voted points than this is infeasible.
    rounds: mask -> vote -> ICP rounds; later rounds mask with the refined estimate.
    icp_*: scaled trimmed ICP (see scaled_icp).
    inlier_threshold_m: a robot point within this of the surface counts as an inlier.
    fpfh_voxels_m / fpfh_scale_hypotheses / fpfh_seeds / ransac_iterations: coarse
        registration hypotheses (used only without an initial estimate), ranked after ICP
        by the share of points within coarse_score_distance_m of the surface.
    reference_points: surface samples the FPFH features of the robot model come from.
    bootstrap_resamples: ICP reruns on resampled robot points that measure the estimate's
        spread (0: not measured).
    silhouette_views / silhouette_max_side / silhouette_max_evals / silhouette_point_weight:
        with masks from a segmentation backend, the estimate is finally refined so the
        projected robot model covers the masks (silhouette_refine) in this many views spread
        over the capture, on a grid of at most silhouette_max_side cells, within this many
        cost evaluations, the point term weighted so (0 views: no silhouette term). Measured
        on a plain white xArm7 (block_into_bowl seed 11, 48 frames 640x480, no stills, masks
        from an oracle): ICP alone 2.57 mm / 0.71 deg; with the term at 160 cells 0.96 mm /
        0.18 deg (5 s), at 320 cells 0.35 mm / 0.034 deg (22 s).
    seed: RANSAC and surface sampling.
    """

    mask_dilation_px: float = 6.0
    mask_max_side: int = 320
    vote_ratio: float = 0.5
    min_track_length: int = 3
    min_robot_points: int = 30
    rounds: int = 2
    icp_iterations: int = 60
    icp_max_correspondence_m: float = 0.05
    icp_trim_fraction: float = 0.6
    icp_mad_factor: float = 3.0
    icp_min_threshold_m: float = 0.003
    icp_tolerance: float = 1e-6
    inlier_threshold_m: float = 0.01
    fpfh_voxels_m: tuple[float, ...] = (0.015, 0.02, 0.03)
    fpfh_scale_hypotheses: tuple[float, ...] = (0.8, 0.9, 1.0, 1.1, 1.25)
    fpfh_seeds: tuple[int, ...] = (0, 1)
    ransac_iterations: int = 50_000
    coarse_score_distance_m: float = 0.005
    reference_points: int = 20_000
    bootstrap_resamples: int = 16
    silhouette_views: int = 12
    silhouette_max_side: int = 320
    silhouette_max_evals: int = 400
    silhouette_point_weight: float = 0.3
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mask_dilation_px < 0 or self.mask_max_side < 16:
            raise ValueError("mask_dilation_px must be >= 0 and mask_max_side >= 16")
        if not 0 < self.vote_ratio <= 1 or self.min_track_length < 1:
            raise ValueError("vote_ratio must be in (0, 1] and min_track_length >= 1")
        if self.min_robot_points < 4 or self.rounds < 1 or self.icp_iterations < 1:
            raise ValueError("min_robot_points >= 4, rounds >= 1 and icp_iterations >= 1")
        if not 0 < self.icp_trim_fraction <= 1:
            raise ValueError("icp_trim_fraction must be in (0, 1]")
        distances = (
            self.icp_max_correspondence_m,
            self.icp_min_threshold_m,
            self.coarse_score_distance_m,
            *self.fpfh_voxels_m,
        )
        if not self.fpfh_voxels_m or min(distances) <= 0:
            raise ValueError("distances and voxel sizes must be positive")
        if self.bootstrap_resamples < 0:
            raise ValueError("bootstrap_resamples must be >= 0")
        if self.silhouette_views < 0 or self.silhouette_max_side < 16:
            raise ValueError("silhouette_views must be >= 0 and silhouette_max_side >= 16")
        if self.silhouette_max_evals < 1:
            raise ValueError("silhouette_max_evals must be >= 1")
        if not self.fpfh_scale_hypotheses or min(self.fpfh_scale_hypotheses) <= 0:
            raise ValueError("fpfh_scale_hypotheses must be positive factors")


@dataclass(frozen=True)
class IcpResult:
    """Scaled trimmed ICP: the estimate target_from_source, RMS distance of the kept pairs
    (target units), the kept fraction, iterations run and whether it converged."""

    sim3: Sim3
    residual_rms: float
    kept_fraction: float
    iterations: int
    converged: bool
    distances: npt.NDArray[np.float64] = field(repr=False)


def scaled_icp(
    source: npt.ArrayLike,
    closest: Callable[[npt.NDArray], tuple[npt.NDArray, npt.NDArray]],
    initial: Sim3,
    *,
    iterations: int = 60,
    max_correspondence: float = 0.05,
    trim_fraction: float = 0.9,
    mad_factor: float = 3.0,
    min_threshold: float = 0.003,
    tolerance: float = 1e-6,
) -> IcpResult:
    """Similarity ICP from source points (N, 3) onto a surface given by `closest` (points ->
    (closest points, distances), target frame), starting at `initial` (target_from_source).

    Each iteration re-solves Umeyama (with scale) from the source points to their closest
    surface points, keeping only pairs closer than min(max_correspondence, mad_factor x the
    robust spread of the distances), never below min_threshold; once that converges, a
    second phase also trims to the trim_fraction quantile of the distances: the robust
    trimming discards mask leakage and SfM outliers. A phase stops when the estimate moves
    less than `tolerance` (relative: meters per meter of spread, radians, scale) or after
    `iterations`; `converged` reports the second phase."""
    src = np.asarray(source, dtype=np.float64)

    def threshold(distances: npt.NDArray, trim: bool) -> float:
        limit = min(max_correspondence, mad_factor * 1.4826 * float(np.median(distances)))
        if trim:
            limit = min(limit, float(np.quantile(distances, trim_fraction)))
        return max(min_threshold, limit)

    current = initial
    placed = initial.apply(src)
    spread = max(float(np.linalg.norm(placed - placed.mean(0), axis=1).max()), 1e-9)
    converged = False
    iteration = 0
    # Two phases: first only outliers by the robust spread are dropped, so the far pairs that
    # carry a sliding offset still pull (a quantile trim from the start freezes an offset
    # along flat faces, measured); then the quantile trim sharpens the converged fit.
    for trim in (False, True):
        converged = False
        for _ in range(iterations):
            iteration += 1
            target, distances = closest(current.apply(src))
            kept = distances <= threshold(distances, trim)
            if kept.sum() < 4:
                break
            try:
                update = umeyama(src[kept], target[kept])
            except ValueError:  # the kept points became collinear: keep the last estimate
                break
            step = sim3_error(update, current)
            current = update
            if (
                step.translation_m < tolerance * spread
                and math.radians(step.rotation_deg) < tolerance
                and step.scale_error < tolerance
            ):
                converged = True
                break
    _, distances = closest(current.apply(src))
    kept = distances <= threshold(distances, True) if len(src) else np.zeros(0, dtype=bool)
    rms = float(np.sqrt(np.mean(distances[kept] ** 2))) if kept.any() else float("inf")
    return IcpResult(
        sim3=current,
        residual_rms=rms,
        kept_fraction=float(kept.mean()) if len(src) else 0.0,
        iterations=iteration,
        converged=converged,
        distances=distances,
    )


@dataclass(frozen=True)
class CoarseCandidate:
    """One FPFH + RANSAC hypothesis: target_from_source, its RANSAC fitness (share of source
    points with a target point within 1.5 voxels), the voxel (meters) and scale factor."""

    sim3: Sim3
    fitness: float
    voxel: float
    scale_factor: float
    seed: int


def coarse_register_fpfh(
    source: npt.ArrayLike,
    target: npt.ArrayLike,
    *,
    voxels: Sequence[float] = (0.015, 0.02, 0.03),
    scale_hypotheses: Sequence[float] = (0.8, 0.9, 1.0, 1.1, 1.25),
    seeds: Sequence[int] = (0, 1),
    ransac_iterations: int = 50_000,
    max_scale_change: float = 1.5,
) -> list[CoarseCandidate]:
    """Global registration hypotheses of a source cloud (any scale, e.g. SfM units) onto a
    target cloud (meters) without an initial estimate: FPFH features + RANSAC with a
    scale-aware point-to-point estimator (open3d), for each voxel size, scale factor and
    seed. FPFH radii are metric, so the source is first brought near the target's scale by
    the ratio of RMS radii times the factor (the source may be a partial view of the
    target). RANSAC's own scale may refine that only within max_scale_change: unconstrained
    it collapses the source into a clump that fits anywhere.

    RANSAC fitness alone ranks wrong poses first on sparse, noisy SfM clouds (measured);
    rank the candidates after refinement instead (select_coarse_candidate)."""
    import open3d as o3d

    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    reg = o3d.pipelines.registration
    guess = _rms_radius(dst) / max(_rms_radius(src), 1e-12)
    candidates = []
    for voxel in voxels:
        target_pcd, target_fpfh = _fpfh(dst, voxel)
        distance = 1.5 * voxel
        for factor in scale_hypotheses:
            pre = Sim3(guess * factor, np.eye(3), np.zeros(3))
            source_pcd, source_fpfh = _fpfh(pre.apply(src), voxel)
            for seed in seeds:
                o3d.utility.random.seed(int(seed))
                answer = reg.registration_ransac_based_on_feature_matching(
                    source_pcd,
                    target_pcd,
                    source_fpfh,
                    target_fpfh,
                    mutual_filter=False,
                    max_correspondence_distance=distance,
                    estimation_method=reg.TransformationEstimationPointToPoint(with_scaling=True),
                    ransac_n=3,
                    checkers=[
                        reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                        reg.CorrespondenceCheckerBasedOnDistance(distance),
                    ],
                    criteria=reg.RANSACConvergenceCriteria(ransac_iterations, 0.9999),
                )
                if answer.fitness <= 0:
                    continue
                try:
                    found = Sim3.from_matrix(np.asarray(answer.transformation))
                except ValueError:
                    continue
                if 1 / max_scale_change <= found.scale <= max_scale_change:
                    candidates.append(
                        CoarseCandidate(
                            found.compose(pre), float(answer.fitness), voxel, factor, int(seed)
                        )
                    )
    return candidates


def select_coarse_candidate(
    source: npt.ArrayLike,
    surface: PosedRobotSurface,
    candidates: Sequence[CoarseCandidate],
    *,
    score_distance_m: float = 0.005,
    **icp_options: Any,
) -> tuple[CoarseCandidate | None, IcpResult | None, float]:
    """Refine each candidate by scaled ICP onto the surface and keep the one with the most
    source points within score_distance_m of it: (candidate, its ICP result, that share)."""
    src = np.asarray(source, dtype=np.float64)
    best: tuple[CoarseCandidate | None, IcpResult | None, float] = (None, None, -1.0)
    for candidate in candidates:
        icp = scaled_icp(src, surface.closest_points, candidate.sim3, **icp_options)
        score = float((icp.distances <= score_distance_m).mean())
        if score > best[2]:
            best = (candidate, icp, score)
    return best


def _rms_radius(points: npt.NDArray) -> float:
    return float(np.sqrt(((points - points.mean(0)) ** 2).sum(1).mean()))


def _fpfh(points: npt.NDArray, voxel: float):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd = pcd.voxel_down_sample(voxel)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    )
    return pcd, fpfh


@dataclass(frozen=True)
class RobotAlignResult:
    """The robot-appearance estimate robot_base_from_sfm (maps SfM points into the robot base
    frame, meters). residual_rms_m: RMS distance of the kept robot points to the posed
    surface; inlier_ratio: share of voted robot points within inlier_threshold_m of it;
    robot_points: points voted robot in the last round; initial: where it started (the
    anchored estimate, one still's, the no-stills pose search's or the coarse FPFH result;
    initial_source says which); spread: RMS change of the estimate over
    bootstrap resamples of the robot points (translation_mm of the robot base origin,
    rotation_deg, scale_percent), how much the few, noisy points pin it down."""

    success: bool
    status: RobotAlignStatus
    reason: str
    robot_base_from_sfm: Sim3 | None = None
    initial: Sim3 | None = None
    initial_source: Literal["given", "fpfh", "one_still", "pose_search", "none"] = "none"
    residual_rms_m: float | None = None
    inlier_ratio: float = 0.0
    robot_points: int = 0
    rounds: tuple[dict[str, Any], ...] = ()
    spread: dict[str, float] | None = None
    timings_s: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "success": self.success,
            "status": self.status,
            "reason": self.reason,
            "spread": self.spread,
            "robot_base_from_sfm": None
            if self.robot_base_from_sfm is None
            else self.robot_base_from_sfm.to_dict(),
            "initial": None if self.initial is None else self.initial.to_dict(),
            "initial_source": self.initial_source,
            "residual_rms_mm": None
            if self.residual_rms_m is None
            else 1000.0 * self.residual_rms_m,
            "inlier_ratio": self.inlier_ratio,
            "robot_points": self.robot_points,
            "rounds": list(self.rounds),
            "timings_s": self.timings_s,
        }


def bootstrap_spread(
    source: npt.ArrayLike,
    surface: PosedRobotSurface,
    estimate: Sim3,
    *,
    resamples: int,
    rng: np.random.Generator,
    **icp_options: Any,
) -> dict[str, float]:
    """How well the source points (SfM frame) pin `estimate` down: scaled ICP from it on
    `resamples` resamples (with replacement) of the points; the RMS of their sim3_error
    against it (translation_mm at the robot base origin, rotation_deg, scale_percent).
    Measured: 1.6-2.8 mm / 0.2-0.3 deg for textured arms (300-500 points), 8-10 mm /
    1.1-1.4 deg for plain white ones (120-160 points), whose actual errors were 1.5-3x that."""
    src = np.asarray(source, dtype=np.float64)
    errors = []
    for _ in range(resamples):
        pick = rng.integers(0, len(src), len(src))
        refit = scaled_icp(src[pick], surface.closest_points, estimate, **icp_options)
        e = sim3_error(refit.sim3, estimate)
        errors.append((e.translation_mm, e.rotation_deg, e.scale_error_percent))
    rms = np.sqrt((np.asarray(errors) ** 2).mean(0))
    return {
        "translation_mm": float(rms[0]),
        "rotation_deg": float(rms[1]),
        "scale_percent": float(rms[2]),
    }


def silhouette_refine(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    masks: MaskSource,
    start: Sim3,
    robot_xyz: npt.ArrayLike,
    params: RobotAlignParams | None = None,
) -> tuple[Sim3, dict[str, Any]]:
    """The silhouette term: refine robot_base_from_sfm so the posed robot model, projected
    into params.silhouette_views registered views (evenly over the capture), covers the
    segmentation backend's robot masks, while the robot's SfM points stay on its surface.

    Cost = mean over the views of (1 - IoU(projected model, mask)) + mean of the squared
    point-to-surface distances, each clipped at inlier_threshold_m and divided by its square
    (so a point term of 1 means every point is off). Powell's method over a 7-parameter
    correction (rotation vector in degrees, translation in millimetres, log scale in percent)
    applied to `start`. Where the arm has few, noisy SfM points (a plain white arm) the
    silhouettes carry the estimate; the masks must come from real segmentation, not from
    projecting the model with an estimate (that would only confirm the estimate). Returns
    (estimate, {views, cost_start, cost_end, iou_start, iou_end, evaluations})."""
    from scipy.optimize import minimize
    from scipy.spatial.transform import Rotation

    params = params or RobotAlignParams()
    points = np.asarray(robot_xyz, dtype=np.float64).reshape(-1, 3)
    n = len(observations.views)
    picked = np.unique(np.linspace(0, n - 1, min(params.silhouette_views, n)).round().astype(int))
    views = []
    for k in picked:
        v = observations.views[int(k)]
        stride = max(
            1, math.ceil(max(v.camera.width, v.camera.height) / params.silhouette_max_side)
        )
        views.append(CameraView(v.image_id, v.name, v.camera, v.sfm_from_camera, stride))
    targets = [np.asarray(masks(v), dtype=bool) for v in views]
    clip = params.inlier_threshold_m

    def placed(x: npt.NDArray) -> Sim3:
        rotation = Rotation.from_rotvec(np.radians(x[:3])).as_matrix()
        return Sim3(math.exp(x[6] / 100.0), rotation, x[3:6] / 1000.0).compose(start)

    def ious(estimate: Sim3) -> list[float]:
        out = []
        for view, target in zip(views, targets, strict=True):
            mine = surface.silhouette(view, estimate)
            out.append(float((mine & target).sum() / max((mine | target).sum(), 1)))
        return out

    def cost(x: npt.NDArray) -> float:
        estimate = placed(x)
        _, d = surface.closest_points(estimate.apply(points))
        point_term = float(np.mean(np.minimum(d, clip) ** 2)) / clip**2 if len(d) else 0.0
        return 1.0 - float(np.mean(ious(estimate))) + params.silhouette_point_weight * point_term

    x0 = np.zeros(7)
    cost_start = cost(x0)
    answer = minimize(
        cost,
        x0,
        method="Powell",
        options={"xtol": 0.02, "ftol": 1e-5, "maxfev": params.silhouette_max_evals},
    )
    best = answer.x if answer.fun <= cost_start else x0
    estimate = placed(best)
    return estimate, {
        "views": len(views),
        "cost_start": cost_start,
        "cost_end": float(min(answer.fun, cost_start)),
        "iou_start": float(np.mean(ious(start))),
        "iou_end": float(np.mean(ious(estimate))),
        "evaluations": int(answer.nfev),
        "step": sim3_error(estimate, start).to_dict(),
    }


def icp_options(params: RobotAlignParams) -> dict[str, Any]:
    """scaled_icp keyword arguments from the method's settings."""
    return {
        "iterations": params.icp_iterations,
        "max_correspondence": params.icp_max_correspondence_m,
        "trim_fraction": params.icp_trim_fraction,
        "mad_factor": params.icp_mad_factor,
        "min_threshold": params.icp_min_threshold_m,
        "tolerance": params.icp_tolerance,
    }


def align_by_robot_appearance(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    *,
    initial: Sim3 | None = None,
    masks: MaskSource | None = None,
    params: RobotAlignParams | None = None,
) -> RobotAlignResult:
    """robot_base_from_sfm from the robot's own appearance in the reconstruction.

    Robot points come from multi-view voting over masks: `masks` when a segmentation backend
    supplies them, else the posed model projected with the current estimate (which needs
    `initial`, e.g. the anchored estimate). Without `initial`, FPFH + RANSAC on the voted
    points gives one (needs `masks`). Then params.rounds of: re-mask with the current
    estimate (projected masks only), re-vote, scaled trimmed ICP onto the posed surface.
    Infeasible (no way to find robot points, too few of them, registration failure) is a
    result with status and reason."""
    params = params or RobotAlignParams()
    timings: dict[str, float] = {}
    started = time.perf_counter()
    if initial is None and masks is None:
        return RobotAlignResult(
            success=False,
            status="no_initial_estimate",
            reason="the robot-appearance method needs an initial estimate (anchoring) or "
            "robot masks from a segmentation backend to find the robot's points",
        )
    current, source = initial, "given" if initial is not None else "none"
    rounds: list[dict[str, Any]] = []
    vote = None
    icp = None
    for r in range(params.rounds):
        t0 = time.perf_counter()
        round_masks = masks
        if round_masks is None:
            # Later rounds start closer to the truth, so their masks need less slack.
            dilation = params.mask_dilation_px if r == 0 else max(2.0, params.mask_dilation_px / 2)
            round_masks = projected_robot_masks(surface, current, dilation)
        vote = vote_robot_points(
            observations,
            round_masks,
            vote_ratio=params.vote_ratio,
            min_track_length=params.min_track_length,
        )
        timings[f"vote_{r}_s"] = time.perf_counter() - t0
        robot_xyz = observations.xyz[vote.is_robot]
        if len(robot_xyz) < params.min_robot_points:
            return RobotAlignResult(
                success=False,
                status="too_few_robot_points",
                reason=f"only {len(robot_xyz)} reconstructed points on the robot, need "
                f"{params.min_robot_points} (robot out of view, or too little surface detail)",
                initial=initial,
                initial_source=source,
                robot_points=len(robot_xyz),
                rounds=tuple(rounds),
                timings_s=timings,
            )
        if current is None:
            t0 = time.perf_counter()
            reference = surface.sample(params.reference_points, np.random.default_rng(params.seed))
            candidates = coarse_register_fpfh(
                robot_xyz,
                reference,
                voxels=params.fpfh_voxels_m,
                scale_hypotheses=params.fpfh_scale_hypotheses,
                seeds=tuple(params.seed + k for k in params.fpfh_seeds),
                ransac_iterations=params.ransac_iterations,
            )
            chosen, _, score = select_coarse_candidate(
                robot_xyz,
                surface,
                candidates,
                score_distance_m=params.coarse_score_distance_m,
                **icp_options(params),
            )
            timings["coarse_s"] = time.perf_counter() - t0
            if chosen is None:
                return RobotAlignResult(
                    success=False,
                    status="coarse_failed",
                    reason=f"FPFH + RANSAC found no registration of the {len(robot_xyz)} "
                    "robot points",
                    robot_points=len(robot_xyz),
                    timings_s=timings,
                )
            coarse = chosen
            rounds.append(
                {
                    "coarse_candidates": len(candidates),
                    "coarse_score": score,
                    "coarse_voxel_m": chosen.voxel,
                    "coarse_scale_factor": chosen.scale_factor,
                }
            )
            current, initial, source = coarse.sim3, coarse.sim3, "fpfh"
        t0 = time.perf_counter()
        icp = scaled_icp(robot_xyz, surface.closest_points, current, **icp_options(params))
        timings[f"icp_{r}_s"] = time.perf_counter() - t0
        rounds.append(
            {
                "robot_points": len(robot_xyz),
                "icp_iterations": icp.iterations,
                "icp_converged": icp.converged,
                "residual_rms_mm": 1000.0 * icp.residual_rms,
                "kept_fraction": icp.kept_fraction,
                "step_from_previous": sim3_error(icp.sim3, current).to_dict(),
            }
        )
        current = icp.sim3
    assert icp is not None and vote is not None
    if masks is not None and params.silhouette_views > 0 and math.isfinite(icp.residual_rms):
        # Backend masks are evidence of their own: let the silhouettes refine the estimate.
        t0 = time.perf_counter()
        current, silhouette = silhouette_refine(
            observations, surface, masks, current, robot_xyz, params
        )
        rounds.append({"silhouette": silhouette})
        timings["silhouette_s"] = time.perf_counter() - t0
        _, distances = surface.closest_points(current.apply(robot_xyz))
        trimmed = distances[distances <= np.quantile(distances, params.icp_trim_fraction)]
        icp = dataclasses.replace(
            icp,
            sim3=current,
            distances=distances,
            residual_rms=float(np.sqrt(np.mean(trimmed**2))),
        )
    timings["total_s"] = time.perf_counter() - started
    if not math.isfinite(icp.residual_rms):
        return RobotAlignResult(
            success=False,
            status="icp_failed",
            reason="scaled ICP kept no robot points",
            initial=initial,
            initial_source=source,
            robot_points=int(vote.is_robot.sum()),
            rounds=tuple(rounds),
            timings_s=timings,
        )
    inlier_ratio = float((icp.distances <= params.inlier_threshold_m).mean())
    spread = None
    if params.bootstrap_resamples > 0:
        t0 = time.perf_counter()
        spread = bootstrap_spread(
            robot_xyz,
            surface,
            current,
            resamples=params.bootstrap_resamples,
            rng=np.random.default_rng(params.seed),
            **icp_options(params),
        )
        timings["bootstrap_s"] = time.perf_counter() - t0
    return RobotAlignResult(
        success=True,
        status="ok",
        reason=f"{int(vote.is_robot.sum())} robot points, ICP residual "
        f"{1000 * icp.residual_rms:.1f} mm rms, {inlier_ratio:.0%} within "
        f"{1000 * params.inlier_threshold_m:.0f} mm",
        robot_base_from_sfm=current,
        initial=initial,
        initial_source=source,
        residual_rms_m=icp.residual_rms,
        inlier_ratio=inlier_ratio,
        robot_points=int(vote.is_robot.sum()),
        rounds=tuple(rounds),
        spread=spread,
        timings_s=timings,
    )


# --- one still: rotation and position from it, scale from the robot ---------------------------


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
    import open3d as o3d

    centres = np.array([v.sfm_from_camera[:3, 3] for v in observations.views]).reshape(-1, 3)
    origin = robot_from_sfm.apply(centres)[observations.obs_view]
    target = robot_from_sfm.apply(observations.xyz)[observations.obs_point]
    ray = target - origin
    length = np.linalg.norm(ray, axis=1)
    rays = np.concatenate([origin, ray / np.maximum(length, 1e-12)[:, None]], axis=1)
    hit = surface.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    return int((hit < length - margin_m).sum())


def initial_from_one_still(
    sfm_from_camera: Matrix4,
    robot_base_from_camera: Matrix4,
    observations: ModelObservations,
    surface: PosedRobotSurface,
    params: RobotAlignParams | None = None,
    *,
    candidates: int = 12,
) -> tuple[Sim3 | None, dict[str, Any]]:
    """A starting robot_base_from_sfm from a single registered still (its pose in the SfM
    frame and its calibrated pose in the robot base frame): the still fixes rotation and
    where its centre goes, leaving only the scale s about that centre. Every model point
    whose ray from the still hits the posed robot gives a scale hypothesis (robot depth in
    meters / SfM depth): right for points on the robot, too small for points hidden behind
    it. Each of `candidates` hypotheses (upper quantiles of those ratios) runs one round of
    the robot-appearance method, scored by its robot inliers minus the observations that
    would see their point through the posed robot (count_seen_through): counting inliers
    alone favours a scene shrunk into the robot (measured). Returns (None, info) when
    nothing fits."""
    import open3d as o3d

    params = params or RobotAlignParams()
    rotation = robot_base_from_camera[:3, :3] @ sfm_from_camera[:3, :3].T
    c_sfm, c_robot = sfm_from_camera[:3, 3], robot_base_from_camera[:3, 3]
    rays = observations.xyz - c_sfm
    depth = np.linalg.norm(rays, axis=1)
    directions = (rays / np.maximum(depth, 1e-12)[:, None]) @ rotation.T
    origins = np.broadcast_to(c_robot, directions.shape)
    hits = surface.scene.cast_rays(
        o3d.core.Tensor(np.concatenate([origins, directions], 1).astype(np.float32))
    )["t_hit"].numpy()
    ratios = hits[np.isfinite(hits)] / depth[np.isfinite(hits)]
    info: dict[str, Any] = {"rays_on_robot": len(ratios)}
    if len(ratios) < params.min_robot_points:
        info["reason"] = f"only {len(ratios)} model points lie along rays through the robot"
        return None, info
    one_round = dataclasses.replace(params, rounds=1, bootstrap_resamples=0)
    best: tuple[float, Sim3 | None] = (-math.inf, None)
    tried = []
    # Points on the robot give the true scale, points hidden behind it smaller ratios, points
    # in front of it (rare) larger ones: the truth sits in the upper part of the distribution.
    for scale in np.unique(np.quantile(ratios, np.linspace(0.5, 0.98, candidates))):
        guess = Sim3(float(scale), rotation, c_robot - scale * rotation @ c_sfm)
        result = align_by_robot_appearance(observations, surface, initial=guess, params=one_round)
        if not result.success:
            tried.append({"scale": float(scale), "status": result.status})
            continue
        estimate = result.robot_base_from_sfm
        on_robot = result.inlier_ratio * result.robot_points
        # A wrong scale shrinks or blows the scene through the robot: scene points then get
        # seen through the posed robot from the cameras that observed them.
        seen_through = count_seen_through(observations, surface, estimate)
        score = on_robot - seen_through
        tried.append(
            {
                "scale": float(scale),
                "robot_points_on_surface": on_robot,
                "seen_through": seen_through,
                "score": score,
            }
        )
        if score > best[0]:
            best = (score, estimate)
    info["hypotheses"] = tried
    if best[1] is None:
        info["reason"] = "no scale hypothesis put robot points on the robot"
    return best[1], info


# --- both methods, cross-checked -------------------------------------------------------------

AlignmentStatus = Literal["ok", "sfm_failed", "no_estimate", "gate_failed"]
AlignmentMethod = Literal["anchoring", "robot_appearance"]


@dataclass(frozen=True)
class AlignmentResult:
    """The align stage's outcome. robot_base_from_sfm: the chosen estimate (maps SfM points
    into the robot base frame, meters) from `method`; anchor / robot: each method's own
    result (None when it did not run); disagreement: robot-appearance vs anchoring, in the
    robot base frame; gates: every quality gate; success only when all passed."""

    success: bool
    status: AlignmentStatus
    reason: str
    robot_base_from_sfm: Sim3 | None
    method: AlignmentMethod | None
    anchor: Any
    robot: RobotAlignResult | None
    disagreement: Sim3Error | None
    gates: tuple[Any, ...]
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def failed_gates(self) -> list[Any]:
        return [g for g in self.gates if not g.passed]

    def to_dict(self) -> dict[str, Any]:
        return {
            "success": self.success,
            "status": self.status,
            "reason": self.reason,
            "method": self.method,
            "robot_base_from_sfm": None
            if self.robot_base_from_sfm is None
            else self.robot_base_from_sfm.to_dict(),
            "anchor": None if self.anchor is None else self.anchor.to_dict(),
            "robot": None if self.robot is None else self.robot.to_dict(),
            "disagreement": None if self.disagreement is None else self.disagreement.to_dict(),
            "gates": [g.to_dict() for g in self.gates],
            "timings_s": self.timings_s,
        }


def align_scene_to_robot(
    sfm_result,
    manifest: WorkspaceManifest,
    stills: Mapping[str, str | Path | None] | Sequence[Any] = (),
    *,
    robot=None,
    anchor_params=None,
    robot_params: RobotAlignParams | None = None,
    gates=None,
    masks: MaskSource | None = None,
    out_dir: str | Path | None = None,
) -> AlignmentResult:
    """SIM(3) from the SfM frame to the robot base frame (meters) by both methods.

    `stills`: {"fixed": path, "wrist": path} (either may be missing) or DeploymentStill
    objects; they are anchored into the model first (anchor.anchor_to_deployment_cameras).
    The robot-appearance method then starts from the anchored estimate (projected-model
    masks); when only one still registered, from that still's pose with the scale found by
    initial_from_one_still; from FPFH + RANSAC when `masks` come from a segmentation
    backend; with no stills and no masks, from pose_search.search_robot_pose. The final estimate is
    the anchored one when it exists: calibrated cameras and hundreds of reprojection residuals
    pin it to 1-2 mm (measured), while the robot's SfM points are few and noisy (1-8 mm on a
    textured arm, 6-30 mm on a plain white one); the robot-appearance estimate stands in when
    anchoring fails (gated on its bootstrap spread) and, when both exist, their disagreement is
    gated. `gates` (QualityGates) decide success; out_dir, when given, receives alignment.json.
    Infeasible is a result (status, reason with the failed gates' messages); only misuse raises."""
    from services.reconstruction.anchor import (
        AnchorParams,
        DeploymentStill,
        anchor_to_deployment_cameras,
        deployment_stills,
    )
    from services.reconstruction.gates import QualityGates, check_reconstruction_gates

    gates = gates or QualityGates()
    started = time.perf_counter()
    timings: dict[str, float] = {}
    report = sfm_result.report

    def finish(result: AlignmentResult) -> AlignmentResult:
        if out_dir is not None:
            import json

            path = Path(out_dir)
            path.mkdir(parents=True, exist_ok=True)
            (path / "alignment.json").write_text(
                json.dumps(result.to_dict(), indent=2) + "\n", encoding="utf-8"
            )
        return result

    if not sfm_result.success:
        checked = tuple(check_reconstruction_gates(gates, sfm=report))
        failed = "; ".join(g.message for g in checked if not g.passed)
        return finish(
            AlignmentResult(
                success=False,
                status="sfm_failed",
                reason=f"structure from motion failed: {sfm_result.reason}"
                + (f" ({failed})" if failed else ""),
                robot_base_from_sfm=None,
                method=None,
                anchor=None,
                robot=None,
                disagreement=None,
                gates=checked,
            )
        )
    if isinstance(stills, Mapping):
        still_list = deployment_stills(
            manifest, stills.get("fixed"), stills.get("wrist"), robot=robot
        )
    else:
        still_list = [s for s in stills if isinstance(s, DeploymentStill)]
        if len(still_list) != len(stills):
            raise TypeError("stills must be a mapping of paths or DeploymentStill objects")

    t0 = time.perf_counter()
    model = sfm_result.load_model()
    observations = ModelObservations.from_model(
        model, mask_max_side=(robot_params or RobotAlignParams()).mask_max_side
    )
    surface = PosedRobotSurface.from_manifest(manifest, robot)
    timings["load_s"] = time.perf_counter() - t0

    anchor = None
    if still_list:
        t0 = time.perf_counter()
        anchor = anchor_to_deployment_cameras(
            model, sfm_result.database_path, still_list, anchor_params or AnchorParams()
        )
        timings["anchor_s"] = time.perf_counter() - t0
    initial = anchor.robot_base_from_sfm if anchor is not None and anchor.success else None
    start, start_source, one_still = initial, "given", None
    registered = [r for r in anchor.stills if r.success] if anchor is not None else []
    if initial is None and masks is None and len(registered) == 1:
        # One still (no wrist camera, or its still failed): it fixes all but the scale.
        t0 = time.perf_counter()
        still = registered[0]
        start, one_still = initial_from_one_still(
            still.sfm_from_camera, still.robot_base_from_camera, observations, surface, robot_params
        )
        one_still["still"] = still.name
        start_source = "one_still"
        timings["one_still_s"] = time.perf_counter() - t0

    searched = None
    if start is None and masks is None and not still_list:
        # No stills and no segmentation backend: find the robot standing on the support by
        # analysis-by-synthesis. (Stills that were uploaded but do not anchor mean the
        # manifest's camera calibration is in doubt, and the dataset is rendered from it:
        # that fails rather than falling back.)
        from services.reconstruction.pose_search import search_robot_pose, support_height

        t0 = time.perf_counter()
        start, searched = search_robot_pose(
            observations, surface, support_height(manifest), robot_params=robot_params
        )
        start_source = "pose_search"
        timings["pose_search_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    robot_result = align_by_robot_appearance(
        observations, surface, initial=start, masks=masks, params=robot_params
    )
    if start is not None and start_source in ("one_still", "pose_search"):
        robot_result = dataclasses.replace(
            robot_result,
            initial_source=start_source,
            rounds=(
                {start_source: searched if start_source == "pose_search" else one_still},
                *robot_result.rounds,
            ),
        )
    elif start is None and searched is not None:
        why = f"no pose hypothesis found the robot: {searched['reason']}"
        robot_result = dataclasses.replace(robot_result, reason=why)
    timings["robot_s"] = time.perf_counter() - t0

    seen = None
    if initial is not None:
        # Is the robot in the capture at all? Points on the posed robot under the anchored
        # estimate (1-2 mm accurate): hundreds when it was filmed, a few table points
        # touching its base when it was not (the robot method's mask votes would count the
        # table seen where the robot should stand).
        _, distances = surface.closest_points(initial.apply(observations.xyz))
        seen = int((distances <= (robot_params or RobotAlignParams()).inlier_threshold_m).sum())
    disagreement = None
    if initial is not None and robot_result.success:
        disagreement = sim3_error(robot_result.robot_base_from_sfm, initial)
    if initial is not None:
        final, method = initial, "anchoring"
    elif robot_result.success:
        final, method = robot_result.robot_base_from_sfm, "robot_appearance"
    else:
        final, method = None, None
    checked = tuple(
        check_reconstruction_gates(
            gates,
            sfm=report,
            anchor=anchor,
            robot=robot_result,
            disagreement=disagreement,
            robot_is_final=method == "robot_appearance",
            robot_points_seen=seen,
        )
    )
    timings["total_s"] = time.perf_counter() - started
    failed = [g for g in checked if not g.passed]
    if final is None:
        status, reason = "no_estimate", "; ".join(g.message for g in failed)
    elif failed:
        status, reason = "gate_failed", "; ".join(g.message for g in failed)
    else:
        status = "ok"
        reason = f"aligned by {method.replace('_', ' ')}"
        if robot_result.initial_source == "one_still" and method == "robot_appearance":
            reason += f", started from the {one_still['still']} still alone"
        if robot_result.initial_source == "pose_search":
            reason += ", found with no stills by the pose search over the support plane"
        if disagreement is not None:
            reason += (
                f"; methods agree within {disagreement.translation_mm:.1f} mm, "
                f"{disagreement.rotation_deg:.2f} deg, {disagreement.scale_error_percent:.2f} %"
            )
            if any("widened" in g.message for g in checked):
                reason += " (a weak cross-check: the robot-appearance estimate is uncertain)"
    return finish(
        AlignmentResult(
            success=status == "ok",
            status=status,
            reason=reason,
            robot_base_from_sfm=final,
            method=method,
            anchor=anchor,
            robot=robot_result,
            disagreement=disagreement,
            gates=checked,
            timings_s=timings,
        )
    )


def write_aligned_model(model_path: str | Path, robot_base_from_sfm: Sim3, out_path: str | Path):
    """Copy the COLMAP model at model_path into out_path with every camera and point mapped
    into the robot base frame (meters): what splat training and rendering consume."""
    from services.reconstruction.sfm import require_pycolmap

    pycolmap = require_pycolmap()
    model = pycolmap.Reconstruction(str(model_path))
    matrix = robot_base_from_sfm.matrix()[:3, :]
    model.transform(pycolmap.Sim3d(matrix))
    out = Path(out_path)
    out.mkdir(parents=True, exist_ok=True)
    model.write(str(out))
    return out
