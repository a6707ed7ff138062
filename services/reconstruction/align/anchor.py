"""Deployment-camera anchoring: register the fixed and wrist camera stills (taken at the capture
joints) into the SfM model by 2D-3D matching and absolute pose, then the similarity
robot_base_from_sfm in closed form from their two poses, refined on the reprojection error."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch
from PIL import Image
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from services.core.errors import InvalidInput
from services.core.geometry import (
    Sim3,
    invert_rigid,
    pose_matrix,
    rotation_angle_deg,
    sim3_from_camera_pairs,
)
from services.core.manifest import Intrinsics, WorkspaceManifest
from services.reconstruction.sfm import colmap_pinhole_params, require_pycolmap
from services.robots import get_robot
from services.robots.kinematics import RobotKinematics

Matrix4 = npt.NDArray[np.float64]
StillStatus = Literal["ok", "no_features", "too_few_matches", "no_pose", "too_few_inliers"]
AnchorStatus = Literal["ok", "too_few_stills", "degenerate"]

# What a user can do about a still that does not register.
_RETAKE = "take it where the camera sees textured scene that the video also filmed"

# Rows of still descriptors compared with the model at once: bounds the similarity matrix
# at about 128 x (observations) float32 (50 MB for 100k observations).
_MATCH_CHUNK = 128


@dataclass(frozen=True)
class AnchorParams:
    """How stills are registered into the model.

    max_ratio: Lowe's ratio test between the best and second-best 3-D point.
    max_descriptor_distance: on unit-norm SIFT descriptors (0 = identical, 2 = opposite).
    ransac_max_error_px: absolute-pose RANSAC inlier threshold (pixels of the still).
    min_inliers / min_inlier_ratio: below either, the still counts as not registered.
    refine: jointly refine the similarity on both stills' reprojection errors (else the
        closed form from the two camera poses is the answer).
    refine_loss_scale_px: Huber scale of that refinement (pixels).
    max_image_size / max_num_features: SIFT extraction of the stills.
    sift_peak_threshold: SIFT's peak threshold for the stills (None: COLMAP's); the scene
        aligner passes the one the model's frames were extracted with (SfmParams'
        retry_peak_threshold lowers it for weakly textured captures).
    guided_rounds / guided_radius_px / guided_min_inliers: a still whose pose has too few
        inliers, but at least guided_min_inliers, is matched again that many times, each
        feature only against the points its pose projects within that many pixels of it
        (ModelFeatureIndex.guided_match); 0 rounds (the default, see the field) turns it off.
    """

    max_ratio: float = 0.8
    max_descriptor_distance: float = 0.7
    ransac_max_error_px: float = 4.0
    min_inliers: int = 25
    min_inlier_ratio: float = 0.1
    refine: bool = True
    refine_loss_scale_px: float = 1.0
    max_image_size: int = 1600
    max_num_features: int = 8192
    sift_peak_threshold: float | None = None
    num_threads: int = 2
    # Off by default: on bench/fidelity.py's brick_tiles xArm7 it registered the fixed still
    # (18 -> 231 inliers, 2.5 px rms) but that still's pose alone left the job 2.6 mm /
    # 0.68 deg / 0.35 % off, outside the 0.5 deg bound, where without it the job is refused.
    guided_rounds: int = 0
    guided_radius_px: float = 12.0
    guided_min_inliers: int = 12

    def __post_init__(self) -> None:
        if not 0 < self.max_ratio <= 1:
            raise ValueError("max_ratio must be in (0, 1]")
        if not 0 < self.max_descriptor_distance <= 2:
            raise ValueError("max_descriptor_distance must be in (0, 2]")
        if self.ransac_max_error_px <= 0 or self.refine_loss_scale_px <= 0:
            raise ValueError("pixel thresholds must be positive")
        if self.min_inliers < 4:
            raise ValueError("min_inliers must be at least 4 (absolute pose needs 3 + 1)")
        if not 0 <= self.min_inlier_ratio < 1:
            raise ValueError("min_inlier_ratio must be in [0, 1)")
        if self.guided_rounds < 0 or self.guided_radius_px <= 0:
            raise ValueError("guided_rounds must be >= 0 and guided_radius_px positive")
        if self.guided_min_inliers < 6:
            raise ValueError("guided_min_inliers must be at least 6")
        if self.sift_peak_threshold is not None and not 0 < self.sift_peak_threshold < 0.1:
            raise ValueError("sift_peak_threshold must be in (0, 0.1) or None")


@dataclass(frozen=True)
class DeploymentStill:
    """One still from a deployment camera: the image file, its intrinsics (OpenCV convention,
    pixels) and its calibrated pose robot_base_from_camera (4x4, meters, OpenCV axes)."""

    name: str
    image_path: Path
    intrinsics: Intrinsics
    robot_base_from_camera: Matrix4


@dataclass(frozen=True)
class StillRegistration:
    """How one still registered. sfm_from_camera: its pose in the SfM frame (4x4, SfM units)
    when registered. matches: 2D-3D candidates after the ratio test; inliers: absolute-pose
    RANSAC inliers; reprojection_rms_px over the inliers. inlier_xy / inlier_xyz hold the
    inlier correspondences (COLMAP pixel convention, SfM frame) for the joint refinement."""

    name: str
    success: bool
    status: StillStatus
    reason: str
    features: int = 0
    matches: int = 0
    inliers: int = 0
    reprojection_rms_px: float | None = None
    sfm_from_camera: Matrix4 | None = None
    robot_base_from_camera: Matrix4 | None = None
    inlier_xy: npt.NDArray[np.float64] | None = field(default=None, repr=False)
    inlier_xyz: npt.NDArray[np.float64] | None = field(default=None, repr=False)
    camera_params: tuple[float, float, float, float] | None = None

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / self.matches if self.matches else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "success": self.success,
            "status": self.status,
            "reason": self.reason,
            "features": self.features,
            "matches": self.matches,
            "inliers": self.inliers,
            "inlier_ratio": self.inlier_ratio,
            "reprojection_rms_px": self.reprojection_rms_px,
            "sfm_from_camera": None
            if self.sfm_from_camera is None
            else self.sfm_from_camera.tolist(),
        }


@dataclass(frozen=True)
class AnchorResult:
    """The anchoring estimate robot_base_from_sfm (maps SfM points to the robot base frame,
    meters) with how it was obtained. closed_form: from the registered stills' poses alone;
    robot_base_from_sfm: after the joint reprojection refinement (or the closed form).
    camera_residuals: per still, how far the estimate puts it from its calibrated pose
    (centre_mm, rotation_deg); reprojection_rms_px: over all inliers after refinement."""

    success: bool
    status: AnchorStatus
    reason: str
    stills: tuple[StillRegistration, ...]
    robot_base_from_sfm: Sim3 | None = None
    closed_form: Sim3 | None = None
    camera_residuals: dict[str, dict[str, float]] = field(default_factory=dict)
    reprojection_rms_px: float | None = None
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def inliers(self) -> int:
        return sum(s.inliers for s in self.stills if s.success)

    @property
    def inlier_ratio(self) -> float:
        matches = sum(s.matches for s in self.stills if s.success)
        return self.inliers / matches if matches else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "success": self.success,
            "status": self.status,
            "reason": self.reason,
            "stills": [s.to_dict() for s in self.stills],
            "robot_base_from_sfm": None
            if self.robot_base_from_sfm is None
            else self.robot_base_from_sfm.to_dict(),
            "closed_form": None if self.closed_form is None else self.closed_form.to_dict(),
            "camera_residuals": self.camera_residuals,
            "reprojection_rms_px": self.reprojection_rms_px,
            "inliers": self.inliers,
            "inlier_ratio": self.inlier_ratio,
            "timings_s": self.timings_s,
        }


# --- the stills' poses in the robot base frame -------------------------------------------------


def wrist_camera_pose(manifest: WorkspaceManifest, robot=None) -> Matrix4 | None:
    """robot_base_from_camera (4x4, meters) of the wrist camera at the capture joints:
    base_pose · FK(wrist-camera link) · hand_eye, or None when the manifest has no wrist
    camera. `robot` (a RobotConfig) defaults to the registry's robot of that name."""
    wrist = manifest.cameras.wrist
    if wrist is None:
        return None
    config = robot or get_robot(manifest.robot.name)
    link = config.wrist_camera_link or config.ee_link
    q = torch.tensor([manifest.robot.capture_joint_positions], dtype=torch.float64)
    base_from_link = RobotKinematics(config).link_poses(q)[link][0].numpy()
    base_pose = manifest.robot.base_pose
    hand_eye = wrist.hand_eye
    return (
        pose_matrix(base_pose.position, base_pose.orientation_wxyz)
        @ base_from_link
        @ pose_matrix(hand_eye.position, hand_eye.orientation_wxyz)
    )


def deployment_stills(
    manifest: WorkspaceManifest,
    fixed_image: str | Path | None,
    wrist_image: str | Path | None = None,
    *,
    robot=None,
) -> list[DeploymentStill]:
    """The stills a job uploaded, with their calibrated poses in the robot base frame: the
    fixed camera's extrinsics, the wrist camera by FK at the capture joints (see
    wrist_camera_pose). Missing images are skipped; a wrist image without a wrist camera in
    the manifest raises InvalidInput."""
    stills = []
    if fixed_image is not None:
        fixed = manifest.cameras.fixed
        pose = pose_matrix(fixed.extrinsics.position, fixed.extrinsics.orientation_wxyz)
        stills.append(DeploymentStill("fixed", Path(fixed_image), fixed.intrinsics, pose))
    if wrist_image is not None:
        if manifest.cameras.wrist is None:
            raise InvalidInput(
                "a wrist-camera still was given but the manifest has no wrist camera",
                errors=[{"path": "cameras.wrist", "message": "missing"}],
            )
        pose = wrist_camera_pose(manifest, robot)
        stills.append(
            DeploymentStill("wrist", Path(wrist_image), manifest.cameras.wrist.intrinsics, pose)
        )
    return stills


# --- 2D-3D matching ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelFeatureIndex:
    """Every observation of a triangulated point in the model as a unit SIFT descriptor
    (float32, (M, 128)), grouped by point: `starts` indexes the first observation of each of
    the P points in `xyz` (P, 3), SfM frame."""

    descriptors: npt.NDArray[np.float32]
    starts: npt.NDArray[np.int64]
    point_ids: npt.NDArray[np.int64]
    xyz: npt.NDArray[np.float64]

    @staticmethod
    def build(model, database_path: str | Path) -> ModelFeatureIndex:
        """From a pycolmap.Reconstruction and the database its images' features are in."""
        pycolmap = require_pycolmap()
        db = pycolmap.Database.open(str(database_path))
        try:
            name_to_id = {image.name: image.image_id for image in db.read_all_images()}
            descriptors, owners = [], []
            for image in model.images.values():
                if not image.has_pose or image.name not in name_to_id:
                    continue
                desc = np.asarray(db.read_descriptors(name_to_id[image.name]).data)
                idx, pids = [], []
                for k, p2d in enumerate(image.points2D):
                    if p2d.has_point3D():
                        idx.append(k)
                        pids.append(p2d.point3D_id)
                if idx:
                    descriptors.append(desc[np.asarray(idx)])
                    owners.append(np.asarray(pids, dtype=np.int64))
        finally:
            db.close()
        if not descriptors:
            empty = np.zeros((0, 128), np.float32)
            return ModelFeatureIndex(
                empty, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
            )
        desc_all = _unit(np.concatenate(descriptors))
        owner = np.concatenate(owners)
        order = np.argsort(owner, kind="stable")
        desc_all, owner = desc_all[order], owner[order]
        point_ids, starts = np.unique(owner, return_index=True)
        xyz = np.array([model.points3D[int(pid)].xyz for pid in point_ids], dtype=np.float64)
        return ModelFeatureIndex(desc_all, starts.astype(np.int64), point_ids, xyz)

    def match(
        self, descriptors: npt.ArrayLike, *, max_ratio: float, max_distance: float
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """(query index, point index into xyz) pairs: each query descriptor's nearest point
        (its closest observation) that passes the ratio test against the second-nearest
        distinct point and max_distance (unit-descriptor Euclidean distance)."""
        q = _unit(np.asarray(descriptors))
        if len(q) == 0 or len(self.starts) < 2:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        rows, cols = [], []
        for lo in range(0, len(q), _MATCH_CHUNK):
            sim = q[lo : lo + _MATCH_CHUNK] @ self.descriptors.T
            # Best observation per point: points seen in many frames get one vote, not many.
            per_point = np.maximum.reduceat(sim, self.starts, axis=1)
            top2 = np.argpartition(-per_point, 1, axis=1)[:, :2]
            s = np.take_along_axis(per_point, top2, axis=1)
            swap = s[:, 1] > s[:, 0]
            best = np.where(swap, top2[:, 1], top2[:, 0])
            s_best, s_second = np.maximum(s[:, 0], s[:, 1]), np.minimum(s[:, 0], s[:, 1])
            d_best = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * s_best))
            d_second = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * s_second))
            keep = (d_best < max_ratio * d_second) & (d_best < max_distance)
            rows.append(lo + np.flatnonzero(keep))
            cols.append(best[keep])
        return np.concatenate(rows).astype(np.int64), np.concatenate(cols).astype(np.int64)

    def guided_match(
        self,
        xy: npt.NDArray[np.float64],
        descriptors: npt.ArrayLike,
        cam_from_sfm: Matrix4,
        cam_params: tuple[float, float, float, float],
        size: tuple[int, int],
        *,
        radius_px: float,
        max_distance: float,
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """(query index, point index into xyz) pairs matched within a pose's reach: each
        keypoint xy (N, 2, COLMAP pixels) against only the points projecting within radius_px
        of it under cam_from_sfm (4x4, SfM frame; PINHOLE cam_params; size = (width, height)),
        the nearest descriptor of those (its closest observation) if within max_distance and
        clearly nearer than the second-nearest distinct point there (ratio 0.9). Windows
        tell a repeated brick's copies apart, which no global ratio test can."""
        uv = _project(cam_from_sfm, cam_params, self.xyz)
        width, height = size
        seen = np.flatnonzero(
            np.isfinite(uv).all(1)
            & (uv[:, 0] >= -radius_px) & (uv[:, 0] <= width + radius_px)
            & (uv[:, 1] >= -radius_px) & (uv[:, 1] <= height + radius_px)
        )  # fmt: skip
        if len(seen) == 0 or len(xy) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        near = cKDTree(uv[seen]).query_ball_point(xy, r=radius_px)
        q = _unit(np.asarray(descriptors))
        ends = np.append(self.starts[1:], len(self.descriptors))
        rows, cols = [], []
        for k, candidates in enumerate(near):
            if not candidates:
                continue
            points = seen[np.asarray(candidates)]
            sims = np.array(
                [float((self.descriptors[self.starts[p] : ends[p]] @ q[k]).max()) for p in points]
            )
            distances = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * sims))
            order = np.argsort(distances)
            best = distances[order[0]]
            if best >= max_distance:
                continue
            if len(order) > 1 and best >= 0.9 * distances[order[1]]:
                continue
            rows.append(k)
            cols.append(points[order[0]])
        return np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)


def _unit(desc: npt.NDArray) -> npt.NDArray[np.float32]:
    d = np.asarray(desc, dtype=np.float32)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _load_gray(path: Path) -> npt.NDArray[np.uint8]:
    if not path.is_file():
        raise InvalidInput(f"no still image at {path}")
    with Image.open(path) as image:
        return np.asarray(image.convert("L"))


def extract_still_features(
    image: npt.NDArray[np.uint8], params: AnchorParams
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint8]]:
    """SIFT keypoints (N, 2; COLMAP convention, the first pixel's centre at 0.5) and
    descriptors (N, 128 uint8) of a grey (H, W) still, as the SfM extraction computes them."""
    pycolmap = require_pycolmap()
    options = pycolmap.FeatureExtractionOptions()
    options.use_gpu = False
    options.num_threads = params.num_threads
    options.max_image_size = params.max_image_size
    options.sift.max_num_features = params.max_num_features
    if params.sift_peak_threshold is not None:
        options.sift.peak_threshold = params.sift_peak_threshold
    extractor = pycolmap.FeatureExtractor.create(options, device=pycolmap.Device.cpu)
    keypoints, descriptors = extractor.extract_from_uint8_array(np.ascontiguousarray(image))
    xy = np.array([[k.x, k.y] for k in keypoints], dtype=np.float64).reshape(-1, 2)
    return xy, np.asarray(descriptors.data)


def register_still(
    still: DeploymentStill, index: ModelFeatureIndex, params: AnchorParams | None = None
) -> StillRegistration:
    """Register one still into the model: SIFT, 2D-3D matching against the model's points,
    LO-RANSAC absolute pose with the still's calibrated intrinsics, non-linear refinement.
    Not registering is a result (status says why), never an exception."""
    pycolmap = require_pycolmap()
    params = params or AnchorParams()
    gray = _load_gray(still.image_path)
    height, width = gray.shape
    xy, desc = extract_still_features(gray, params)
    base = {
        "name": still.name,
        "features": len(xy),
        "robot_base_from_camera": still.robot_base_from_camera,
    }
    if len(xy) < params.min_inliers:
        return StillRegistration(
            success=False,
            status="no_features",
            reason=f"{still.name} still: only {len(xy)} SIFT features, need "
            f"{params.min_inliers} (blank or blurred image?): {_RETAKE}, in focus",
            **base,
        )
    rows, cols = index.match(
        desc, max_ratio=params.max_ratio, max_distance=params.max_descriptor_distance
    )
    base["matches"] = len(rows)
    if len(rows) < params.min_inliers:
        return StillRegistration(
            success=False,
            status="too_few_matches",
            reason=f"{still.name} still: {len(rows)} feature matches with the model, need "
            f"{params.min_inliers} of its {len(xy)} features (does the capture film what this "
            f"camera sees?): {_RETAKE}",
            **base,
        )
    cam_params = tuple(colmap_pinhole_params(still.intrinsics, width, height)[:4])
    camera = pycolmap.Camera(model="PINHOLE", width=width, height=height, params=list(cam_params))
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = params.ransac_max_error_px
    # Seeded RANSAC (-1 would draw a random seed): the same inputs give the same pose.
    estimation.ransac.random_seed = 0
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = False
    refinement.refine_extra_params = False
    points2d, points3d = xy[rows], index.xyz[cols]
    answer = pycolmap.estimate_and_refine_absolute_pose(
        points2d, points3d, camera, estimation, refinement
    )
    if answer is None:
        return StillRegistration(
            success=False,
            status="no_pose",
            reason=f"{still.name} still: absolute pose RANSAC found no pose from "
            f"{len(rows)} matches: {_RETAKE}",
            **base,
        )
    mask = np.asarray(answer["inlier_mask"], dtype=bool)
    inliers = int(mask.sum())
    cam_from_sfm = _rigid_matrix(answer["cam_from_world"])
    guided = ""
    too_few = inliers < params.min_inliers or inliers < params.min_inlier_ratio * len(rows)
    # From fewer than guided_min_inliers the pose is a chance one (the brick_tiles wrist
    # still's 6 of 164 led guided matching to 26 inliers on the wrong copy, 443 mm off).
    for _ in range(params.guided_rounds if too_few and inliers >= params.guided_min_inliers else 0):
        # A repetitive texture (brick, tiles) sends most global matches to the wrong copy of
        # a brick (bench/fidelity.py brick_tiles: 18 of 541 fixed-still matches were pose
        # inliers); the pose the few right ones give tells which copy each feature sees.
        g_rows, g_cols = index.guided_match(
            xy, desc, cam_from_sfm, cam_params, (width, height),
            radius_px=params.guided_radius_px, max_distance=params.max_descriptor_distance,
        )  # fmt: skip
        if len(g_rows) < params.min_inliers:
            break
        retry = pycolmap.estimate_and_refine_absolute_pose(
            xy[g_rows], index.xyz[g_cols], camera, estimation, refinement
        )
        if retry is None or int(np.sum(retry["inlier_mask"])) <= inliers:
            break
        rows, cols = g_rows, g_cols
        points2d, points3d = xy[rows], index.xyz[cols]
        mask = np.asarray(retry["inlier_mask"], dtype=bool)
        inliers = int(mask.sum())
        cam_from_sfm = _rigid_matrix(retry["cam_from_world"])
        base["matches"] = len(rows)
        guided = " after matching guided by the pose (repetitive texture?)"
    rms = _reprojection_rms(cam_from_sfm, cam_params, points2d[mask], points3d[mask])
    base.update(inliers=inliers, reprojection_rms_px=rms, camera_params=cam_params)
    if inliers < params.min_inliers or inliers < params.min_inlier_ratio * len(rows):
        return StillRegistration(
            success=False,
            status="too_few_inliers",
            reason=f"{still.name} still: {inliers} of {len(rows)} matches are pose inliers"
            f"{guided}, need {params.min_inliers} and {params.min_inlier_ratio:.0%}: {_RETAKE}",
            **base,
        )
    return StillRegistration(
        success=True,
        status="ok",
        reason=f"{still.name} still registered with {inliers} inliers ({rms:.2f} px rms)" + guided,
        sfm_from_camera=invert_rigid(cam_from_sfm),
        inlier_xy=points2d[mask],
        inlier_xyz=points3d[mask],
        **base,
    )


def _rigid_matrix(rigid) -> Matrix4:
    m = np.eye(4)
    m[:3, :] = np.asarray(rigid.matrix())
    return m


def _project(cam_from_x: Matrix4, cam_params, xyz: npt.NDArray) -> npt.NDArray:
    fx, fy, cx, cy = cam_params
    p = xyz @ cam_from_x[:3, :3].T + cam_from_x[:3, 3]
    z = np.where(p[:, 2] > 1e-9, p[:, 2], np.nan)
    return np.stack([fx * p[:, 0] / z + cx, fy * p[:, 1] / z + cy], axis=1)


def _reprojection_rms(cam_from_x: Matrix4, cam_params, xy, xyz) -> float:
    err = _project(cam_from_x, cam_params, xyz) - xy
    return float(np.sqrt(np.nanmean((err**2).sum(1)))) if len(xy) else float("nan")


# --- the similarity ----------------------------------------------------------------------------


def anchor_to_deployment_cameras(
    model,
    database_path: str | Path,
    stills: Sequence[DeploymentStill],
    params: AnchorParams | None = None,
    *,
    index: ModelFeatureIndex | None = None,
) -> AnchorResult:
    """robot_base_from_sfm from deployment stills registered into `model` (a
    pycolmap.Reconstruction whose features are in database_path): closed form from the
    registered stills' poses (sim3_from_camera_pairs), then, with params.refine, a joint
    7-DoF refinement of the similarity minimising every inlier's reprojection error in its
    still given that still's calibrated pose (Huber loss). Needs two registered stills with
    distinct centres; otherwise success is False and status says why."""
    params = params or AnchorParams()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    index = index or ModelFeatureIndex.build(model, database_path)
    timings["index_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    registrations = tuple(register_still(s, index, params) for s in stills)
    timings["register_s"] = time.perf_counter() - t0
    ok = [r for r in registrations if r.success]
    if len(ok) < 2:
        why = "; ".join(r.reason for r in registrations if not r.success) or "none given"
        return AnchorResult(
            success=False,
            status="too_few_stills",
            reason=f"anchoring needs two registered deployment stills, got {len(ok)} of "
            f"{len(registrations)} ({why})",
            stills=registrations,
            timings_s=timings,
        )
    sfm_poses = np.stack([r.sfm_from_camera for r in ok])
    robot_poses = np.stack([r.robot_base_from_camera for r in ok])
    try:
        closed = sim3_from_camera_pairs(sfm_poses, robot_poses)
    except ValueError as exc:
        return AnchorResult(
            success=False,
            status="degenerate",
            reason=f"the registered stills cannot fix the similarity: {exc}",
            stills=registrations,
            timings_s=timings,
        )
    final = closed
    t0 = time.perf_counter()
    if params.refine:
        final = refine_sim3_on_reprojection(closed, ok, loss_scale_px=params.refine_loss_scale_px)
    timings["refine_s"] = time.perf_counter() - t0
    residuals = {}
    for r in ok:
        predicted = final.apply_to_pose(r.sfm_from_camera)
        residuals[r.name] = {
            "centre_mm": 1000.0
            * float(np.linalg.norm(predicted[:3, 3] - r.robot_base_from_camera[:3, 3])),
            "rotation_deg": rotation_angle_deg(
                predicted[:3, :3].T @ r.robot_base_from_camera[:3, :3]
            ),
        }
    rms = _joint_reprojection_rms(final, ok)
    return AnchorResult(
        success=True,
        status="ok",
        reason=f"anchored by {', '.join(r.name for r in ok)} "
        f"({sum(r.inliers for r in ok)} inliers, {rms:.2f} px rms)",
        stills=registrations,
        robot_base_from_sfm=final,
        closed_form=closed,
        camera_residuals=residuals,
        reprojection_rms_px=rms,
        timings_s=timings,
    )


def _joint_reprojection_rms(robot_from_sfm: Sim3, registrations) -> float:
    sq, n = 0.0, 0
    for r in registrations:
        cam_from_robot = invert_rigid(r.robot_base_from_camera)
        err = _project(cam_from_robot, r.camera_params, robot_from_sfm.apply(r.inlier_xyz))
        d2 = ((err - r.inlier_xy) ** 2).sum(1)
        sq += float(np.nansum(d2))
        n += int(np.isfinite(d2).sum())
    return float(np.sqrt(sq / n)) if n else float("nan")


def refine_sim3_on_reprojection(
    initial: Sim3, registrations: Sequence[StillRegistration], *, loss_scale_px: float = 1.0
) -> Sim3:
    """Refine robot_base_from_sfm so that each registration's inlier 3-D points (SfM frame),
    mapped into the robot base frame and seen from the still's calibrated pose, land on their
    keypoints. 7 parameters (rotation vector, translation in meters, log scale) perturb the
    similarity about the points' centroid in the robot frame; scipy least squares with a
    Huber loss of loss_scale_px pixels."""
    cams = [
        (invert_rigid(r.robot_base_from_camera), r.camera_params, r.inlier_xy, r.inlier_xyz)
        for r in registrations
    ]
    all_xyz = np.concatenate([c[3] for c in cams])
    centre = initial.apply(all_xyz).mean(0)

    def perturbed(x: npt.NDArray) -> Sim3:
        rot = Rotation.from_rotvec(x[:3]).as_matrix()
        scale = float(np.exp(x[6]))
        # y = centre + s R (p - centre) + t, applied after `initial`.
        delta = Sim3(scale, rot, centre - scale * rot @ centre + x[3:6])
        return delta.compose(initial)

    def residuals(x: npt.NDArray) -> npt.NDArray:
        sim = perturbed(x)
        out = []
        for cam_from_robot, cam_params, xy, xyz in cams:
            err = _project(cam_from_robot, cam_params, sim.apply(xyz)) - xy
            out.append(np.nan_to_num(err, nan=1e3).reshape(-1))
        return np.concatenate(out)

    solution = least_squares(
        residuals, np.zeros(7), loss="huber", f_scale=loss_scale_px, method="trf", x_scale="jac"
    )
    return perturbed(solution.x)
