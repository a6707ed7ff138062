"""The robot found in a reconstruction with no stills and no masks: analysis by synthesis.

The SfM model's dominant level plane is the support the robot stands on (its height in the
robot base frame comes from the manifest's objects resting on it), which fixes two rotations
and the height; "level": within a few degrees of the level the cameras were held to (their x
axes stay level in a hand-held video), so a wall or a cupboard front, the biggest plane when
the table itself is textureless, is passed over. The tallest cluster of points above it is
the robot. With no level plane (a plain table), the cameras' level and the bottom of the
biggest cluster of points stand in for it. What is left -- yaw about the level, scale and
the in-plane offset -- is searched: every (yaw, scale) hypothesis places the posed robot
model over the cluster, is scored by how many cluster points then lie on the model's
surface, and the best few run scaled ICP and are re-scored by free-space consistency
(points on the surface minus observations that would see their point through the posed
robot). The winner starts the robot-appearance method's mask-vote-ICP rounds
(appearance.align_by_robot_appearance)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import open3d as o3d
from scipy.spatial import cKDTree

from services.core.geometry import Sim3, ransac_plane
from services.core.manifest import WorkspaceManifest
from services.reconstruction.align.icp import icp_options, scaled_icp
from services.reconstruction.align.observations import ModelObservations, count_seen_through
from services.reconstruction.align.params import RobotAlignParams
from services.reconstruction.align.surface import PosedRobotSurface


@dataclass(frozen=True)
class PoseSearchParams:
    """How search_robot_pose looks (lengths as fractions of the model's extent, the robust
    radius of its points about their median, unless named _m: meters in the robot frame).

    plane_threshold: RANSAC distance of a point to the support plane.
    above_plane: points higher than this over the plane are candidates for the robot.
    cluster_eps / cluster_min_points: DBSCAN over those candidates.
    support_radius: a point stands over the support when its foot on the plane is this close
        to a support point's; the cluster with most such points is taken for the robot.
    yaw_steps: yaw hypotheses about the plane normal, evenly over a full turn.
    scale_factors: multiples of the scale that matches the cluster's height to the posed
        robot's height above the support.
    surface_distance_m: a cluster point this close to the placed surface counts for it.
    shortlist: yaws (each at its best-scoring scale) refined by ICP (icp_iterations per
        phase) and scored by free-space consistency.
    max_points: the cluster is subsampled (seeded) to this many points for the search.
    max_support_tilt_deg: a plane is taken for the support only when its normal is this
        close to the level the cameras were held to (camera_level; measured: 1-2 deg for the
        table of a hand-held orbit, 90 deg for the wall behind it, 36 deg for a 64-point patch
        of a Panda's base); support_candidates planes are tried, biggest first (each next one
        among the points the earlier ones left), a later one only while it holds at least
        min_support_share of the biggest one's points (not a flat face of the robot or of a
        box). The cameras' level is determined only when their x axes turn by at least
        min_camera_turn_deg (rms; an orbit, not a pan from one place); otherwise a plane is
        passed over only when it is more than wall_tilt_deg off their mean up (a wall). With no
        level plane the search stands the robot on the cameras' level (_level_from_cameras)
        when it is determined and their rms roll is at most max_camera_roll_deg.
    seed: RANSAC and subsampling.
    """

    plane_threshold: float = 0.004
    above_plane: float = 0.02
    cluster_eps: float = 0.15
    support_radius: float = 0.1
    cluster_min_points: int = 5
    yaw_steps: int = 36
    scale_factors: tuple[float, ...] = (0.75, 0.82, 0.9, 1.0, 1.1, 1.2, 1.32)
    surface_distance_m: float = 0.01
    shortlist: int = 36
    icp_iterations: int = 30
    max_points: int = 1500
    max_support_tilt_deg: float = 15.0
    support_candidates: int = 3
    min_support_share: float = 0.25
    max_camera_roll_deg: float = 5.0
    min_camera_turn_deg: float = 10.0
    wall_tilt_deg: float = 60.0
    seed: int = 0

    def __post_init__(self) -> None:
        fractions = (self.plane_threshold, self.above_plane, self.cluster_eps, self.support_radius)
        if min(fractions) <= 0 or self.surface_distance_m <= 0:
            raise ValueError("PoseSearchParams distances must be positive")
        if self.yaw_steps < 4 or self.shortlist < 1 or self.cluster_min_points < 1:
            raise ValueError("yaw_steps >= 4, shortlist >= 1 and cluster_min_points >= 1")
        if not self.scale_factors or min(self.scale_factors) <= 0:
            raise ValueError("scale_factors must be positive")
        if self.max_points < 100 or self.icp_iterations < 1:
            raise ValueError("max_points must be >= 100 and icp_iterations >= 1")
        if not 0.0 < self.max_support_tilt_deg < 90.0 or self.support_candidates < 1:
            raise ValueError("max_support_tilt_deg in (0, 90) and support_candidates >= 1")
        if not 0.0 < self.wall_tilt_deg < 90.0:
            raise ValueError("wall_tilt_deg must be in (0, 90)")
        if not 0.0 < self.max_camera_roll_deg < 90.0 or not 0.0 < self.min_camera_turn_deg < 90.0:
            raise ValueError("max_camera_roll_deg and min_camera_turn_deg must be in (0, 90)")


def support_height(manifest: WorkspaceManifest) -> float:
    """Height (meters, robot base frame) of the surface the objects rest on: the median of
    their initial bottoms (position z minus half their height); 0 without objects."""
    bottoms = [o.initial_pose.position[2] - o.size_m[2] / 2 for o in manifest.objects]
    return float(np.median(bottoms)) if bottoms else 0.0


def _rotation_between(a: npt.NDArray, b: npt.NDArray) -> npt.NDArray[np.float64]:
    """The smallest rotation taking unit vector a onto unit vector b."""
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1 + 1e-9:  # opposite: half a turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def _rot_z(angle: float) -> npt.NDArray[np.float64]:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def search_robot_pose(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    support_z_m: float,
    params: PoseSearchParams | None = None,
    robot_params: RobotAlignParams | None = None,
) -> tuple[Sim3 | None, dict[str, Any]]:
    """A robot_base_from_sfm hypothesis from the model alone (see the module docstring), and
    what the search saw (plane, cluster, the shortlist's scores, timings). (None, info with
    a `reason`) when the model has no support plane or nothing stands on it."""
    params = params or PoseSearchParams()
    robot_params = robot_params or RobotAlignParams()
    started = time.perf_counter()
    xyz = observations.xyz
    info: dict[str, Any] = {"points": len(xyz)}
    if len(xyz) < 100:
        info["reason"] = f"only {len(xyz)} reconstructed points: too few to find a support plane"
        return None, info
    centre = np.median(xyz, axis=0)
    extent = float(np.median(np.linalg.norm(xyz - centre, axis=1)))
    level = camera_level(observations, params.min_camera_turn_deg)
    info["camera_level"] = {
        "roll_deg": round(level.roll_deg, 2),
        "turn_deg": round(level.turn_deg, 1),
        "determined": level.determined,
    }
    plane = _support_plane(observations, level, params, extent, info)
    if plane is not None:
        normal, offset, inliers = plane
        heights = xyz @ normal + offset
        info["support"] = "plane"
        info["plane_inlier_fraction"] = len(inliers) / len(xyz)
        cluster = _robot_cluster(xyz, heights, normal, inliers, params, robot_params, extent, info)
    else:
        stood = _level_from_cameras(observations, level, params, robot_params, extent, info)
        if stood is None:
            return None, info
        normal, offset, cluster = stood
        heights = xyz @ normal + offset
        info["support"] = "cameras"
    if cluster is None:
        return None, info
    rng = np.random.default_rng(params.seed)
    if len(cluster) > params.max_points:
        cluster = np.sort(rng.choice(cluster, params.max_points, replace=False))
    points = xyz[cluster]

    on_plane = points - np.outer(points @ normal + offset, normal)
    robot_height = float(surface.vertices[:, 2].max()) - support_z_m
    cluster_height = float(np.quantile(heights[cluster], 0.98))
    base_scale = robot_height / max(cluster_height, 1e-12)
    # Where the placed cluster's footprint centre goes: the model's visible-ish centre.
    model_xy = surface.sample(4000, rng)[:, :2].mean(axis=0)
    info["base_scale"] = base_scale

    t0 = time.perf_counter()
    tilt = _rotation_between(normal, np.array([0.0, 0.0, 1.0]))
    scored = _placement_hypotheses(
        points, surface, support_z_m, tilt, base_scale, model_xy, on_plane.mean(axis=0), params
    )
    info["hypotheses"] = len(scored)
    info["coarse_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    best, shortlist = _refine_shortlist(points, observations, surface, scored, params, robot_params)
    info["shortlist"] = shortlist
    info["refine_s"] = time.perf_counter() - t0
    info["total_s"] = time.perf_counter() - started
    if best is None:
        info["reason"] = "no pose hypothesis put the cluster above the support on the robot"
    return best, info


@dataclass(frozen=True)
class CameraLevel:
    """The up direction the cameras were held level to (camera_level): `up` (unit, SfM
    frame), their rms roll off it and how far their x axes turn (rms, degrees); with too
    little turn (a straight pan) the level is not determined about the common x axis, and
    `up` is the cameras' mean up (tilted by their pitch)."""

    up: npt.NDArray[np.float64]
    roll_deg: float
    turn_deg: float
    determined: bool


def camera_level(observations: ModelObservations, min_turn_deg: float = 10.0) -> CameraLevel:
    """A camera held upright keeps its x axis level, so up is the direction the cameras' x
    axes are all closest to perpendicular to, turned towards their mean up (-y in OpenCV).
    Measured on hand-held orbits: 1.4 deg from the truth, where the mean camera up is 7 deg
    off (tilted towards where the cameras look). Determined only when the x axes turn by at
    least min_turn_deg (rms) about it."""
    rights = np.array([v.sfm_from_camera[:3, 0] for v in observations.views])
    ups = np.array([-v.sfm_from_camera[:3, 1] for v in observations.views])
    eigenvalues, eigenvectors = np.linalg.eigh(rights.T @ rights)

    def spread(value: float) -> float:
        return math.degrees(math.asin(min(1.0, math.sqrt(max(value, 0.0) / len(rights)))))

    roll, turn = spread(eigenvalues[0]), spread(eigenvalues[1])
    if turn < min_turn_deg:
        mean_up = ups.mean(axis=0)
        return CameraLevel(mean_up / np.linalg.norm(mean_up), roll, turn, False)
    up = eigenvectors[:, 0]
    up = up if float(np.mean(ups @ up)) >= 0 else -up
    return CameraLevel(up, roll, turn, True)


def _support_plane(
    observations: ModelObservations,
    level: CameraLevel,
    params: PoseSearchParams,
    extent: float,
    info: dict,
) -> tuple[npt.NDArray[np.float64], float, npt.NDArray[np.int64]] | None:
    """The support: of the model's biggest planes (`ransac_plane`, seeded; each next one fitted
    to the points the earlier ones left), the first the cameras are held upright above, as
    (unit normal pointing towards the cameras, offset, inlier indices): normal . x + offset is
    a point's height over it. None, info["reason"] saying why, when no plane is level."""
    xyz = observations.xyz
    centres = np.array([v.sfm_from_camera[:3, 3] for v in observations.views])
    # Against the cameras' mean up (tilted by their pitch) only the wall test is possible.
    tilt_deg = params.max_support_tilt_deg if level.determined else params.wall_tilt_deg
    remaining = np.arange(len(xyz))
    seen: list[dict[str, Any]] = []
    info["support_candidates"] = seen
    for _ in range(params.support_candidates):
        if len(remaining) < 3:
            break
        fit = ransac_plane(
            xyz[remaining], params.plane_threshold * extent, iterations=2000, seed=params.seed
        )
        if fit is None:
            break
        # The cameras look down on the support.
        fit = fit.facing(centres)
        upright = float(level.up @ fit.normal)
        inliers = remaining[fit.inliers]
        if seen and len(inliers) < params.min_support_share * seen[0]["points"]:
            break
        seen.append({"points": len(inliers), "upright": round(upright, 3)})
        if upright >= math.cos(math.radians(tilt_deg)):
            return fit.normal, float(fit.offset), inliers
        remaining = np.setdiff1d(remaining, inliers)
    if not seen:
        info["reason"] = "the reconstructed points span no plane: no support to search on"
        return None
    planes = ", ".join(
        f"{c['points']} points at {math.degrees(math.acos(max(-1.0, min(1.0, c['upright'])))):.0f}"
        " deg from level" for c in seen
    )
    info["reason"] = (
        f"no level support among the reconstructed planes ({planes}; of {len(xyz)} points): "
        "the table the robot stands on gave too few features to find it (a plain, "
        "textureless table?): lay a textured mat or cloth on it, or upload the "
        "deployment-camera stills"
    )
    return None


def _level_from_cameras(
    observations: ModelObservations,
    level: CameraLevel,
    params: PoseSearchParams,
    robot_params: RobotAlignParams,
    extent: float,
    info: dict[str, Any],
) -> tuple[npt.NDArray[np.float64], float, npt.NDArray[np.int64]] | None:
    """Level and the robot without a support plane (a textureless table gives too few points
    for one): up is the cameras' level (camera_level), the robot the biggest cluster of
    points, standing where its lowest points are. As (unit up, offset putting the cluster's
    1st-percentile height at 0, cluster indices), or None with info["reason"] (the plane
    search's reason, then this one's)."""
    xyz = observations.xyz
    up = level.up
    plane_reason = info.pop("reason", "no support plane")
    if not level.determined:
        info["reason"] = (
            f"{plane_reason}; nor do the cameras give a level: their x axes turn only "
            f"{level.turn_deg:.1f} deg (rms; need {params.min_camera_turn_deg:g}): film "
            "walking around the robot, not panning from one place"
        )
        return None
    if level.roll_deg > params.max_camera_roll_deg:
        info["reason"] = (
            f"{plane_reason}; nor do the cameras give a level: their x axes lean "
            f"{level.roll_deg:.1f} deg (rms) off any common level plane (more than "
            f"{params.max_camera_roll_deg:g}: the camera was rolled while filming)"
        )
        return None
    labels = _dbscan(xyz, params, extent)
    if labels.max() < 0:
        info["reason"] = f"{plane_reason}; and the points form no cluster to take for the robot"
        return None
    cluster = np.flatnonzero(labels == np.bincount(labels[labels >= 0]).argmax())
    what = f"{plane_reason}; and the biggest cluster of points"
    if not _robot_sized(cluster, what, robot_params, info):
        return None
    offset = -float(np.quantile(xyz[cluster] @ up, 0.01))
    return up, offset, cluster


def _robot_cluster(
    xyz: npt.NDArray[np.float64],
    heights: npt.NDArray[np.float64],
    normal: npt.NDArray[np.float64],
    inliers: npt.NDArray[np.int64],
    params: PoseSearchParams,
    robot_params: RobotAlignParams,
    extent: float,
    info: dict[str, Any],
) -> npt.NDArray[np.int64] | None:
    """Indices of the points taken for the robot: of the DBSCAN clusters above the support
    plane, the one with most points standing over the support. None (info["reason"] says
    why) when too few points stand above the plane or on the support."""
    candidates = np.flatnonzero(heights > params.above_plane * extent)
    if len(candidates) < robot_params.min_robot_points:
        info["reason"] = (
            f"only {len(candidates)} reconstructed points stand above the support plane: "
            "the robot is out of view, or in view but gives too few features to find it "
            "(upload the deployment-camera stills)"
        )
        return None
    labels = _dbscan(xyz[candidates], params, extent)
    # The robot stands on the support: of the clusters above the plane, the one with most
    # points over it (walls and furniture around the support are above the plane too, but
    # beside it); "over": the point's foot within support_radius of a support point's.
    tilt = _rotation_between(normal, np.array([0.0, 0.0, 1.0]))
    feet = (xyz @ tilt.T)[:, :2]
    support = cKDTree(feet[np.asarray(inliers, dtype=np.int64)])
    radius = params.support_radius * extent
    near = support.query(feet[candidates], distance_upper_bound=radius)[0] < np.inf
    over = np.bincount(labels[(labels >= 0) & near], minlength=max(int(labels.max()) + 1, 1))
    if over.max() == 0:
        info["reason"] = "no cluster of reconstructed points stands on the support plane"
        return None
    cluster = candidates[labels == over.argmax()]
    if not _robot_sized(cluster, "the biggest cluster on the support", robot_params, info):
        return None
    return cluster


def _dbscan(
    xyz: npt.NDArray[np.float64], params: PoseSearchParams, extent: float
) -> npt.NDArray[np.int64]:
    """open3d's DBSCAN labels of the points (-1: noise) at the search's radius."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    return np.asarray(cloud.cluster_dbscan(params.cluster_eps * extent, params.cluster_min_points))


def _robot_sized(
    cluster: npt.NDArray[np.int64], what: str, robot_params: RobotAlignParams, info: dict
) -> bool:
    """Whether the cluster taken for the robot has enough points (recorded in info, with the
    reason when it has not; `what` names the cluster in it)."""
    info["cluster_points"] = len(cluster)
    if len(cluster) >= robot_params.min_robot_points:
        return True
    info["reason"] = (
        f"{what} has {len(cluster)} points, need {robot_params.min_robot_points}: the robot is "
        "out of view, or in view but gives too few features to find it (upload the "
        "deployment-camera stills)"
    )
    return False


def _placement_hypotheses(
    points: npt.NDArray[np.float64],
    surface: PosedRobotSurface,
    support_z_m: float,
    tilt: npt.NDArray[np.float64],
    base_scale: float,
    model_xy: npt.NDArray[np.float64],
    cluster_xy_sfm: npt.NDArray[np.float64],
    params: PoseSearchParams,
) -> list[tuple[float, Sim3, float, float]]:
    """Every (scale factor, yaw) placement of the cluster over the posed robot as (share of
    cluster points within surface_distance_m of the surface, placement, yaw, factor)."""
    scored: list[tuple[float, Sim3, float, float]] = []
    for factor in params.scale_factors:
        scale = base_scale * factor
        for k in range(params.yaw_steps):
            yaw = 2 * math.pi * k / params.yaw_steps
            rotation = _rot_z(yaw) @ tilt
            # Heights go to support_z_m + scale * height; the footprint centre to model_xy.
            foot = scale * rotation @ cluster_xy_sfm
            translation = np.array(
                [model_xy[0] - foot[0], model_xy[1] - foot[1], support_z_m - foot[2]]
            )
            guess = Sim3(scale, rotation, translation)
            _, distances = surface.closest_points(guess.apply(points))
            share = float((distances < params.surface_distance_m).mean())
            scored.append((share, guess, yaw, factor))
    return scored


def _refine_shortlist(
    points: npt.NDArray[np.float64],
    observations: ModelObservations,
    surface: PosedRobotSurface,
    scored: list[tuple[float, Sim3, float, float]],
    params: PoseSearchParams,
    robot_params: RobotAlignParams,
) -> tuple[Sim3 | None, list[dict[str, Any]]]:
    """The best placement per yaw, best first, refined by scaled ICP and scored by
    free-space consistency (points on the surface minus observations seen through the
    robot): (the winner or None, the shortlist's scores)."""
    # One hypothesis per yaw (its best scale), best first: a shortlist of distinct yaws.
    per_yaw: dict[float, tuple[float, Sim3, float, float]] = {}
    for item in scored:
        if item[2] not in per_yaw or item[0] > per_yaw[item[2]][0]:
            per_yaw[item[2]] = item
    ranked = sorted(per_yaw.values(), key=lambda item: -item[0])
    shortlist = []
    best: tuple[float, Sim3 | None] = (-math.inf, None)
    search_icp = icp_options(robot_params) | {"iterations": params.icp_iterations}
    for share, guess, yaw, factor in ranked[: params.shortlist]:
        icp = scaled_icp(points, surface.closest_points, guess, **search_icp)
        if not math.isfinite(icp.residual_rms):
            continue
        on_surface = int((icp.distances <= robot_params.inlier_threshold_m).sum())
        seen_through = count_seen_through(observations, surface, icp.sim3)
        score = on_surface - seen_through
        shortlist.append(
            {
                "yaw_deg": math.degrees(yaw),
                "scale_factor": factor,
                "coarse_share": share,
                "on_surface": on_surface,
                "seen_through": seen_through,
                "score": score,
            }
        )
        if score > best[0]:
            best = (score, icp.sim3)
    return best[1], shortlist
