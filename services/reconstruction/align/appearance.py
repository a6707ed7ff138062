"""The robot-appearance method (paper): robot points found by multi-view mask voting over
SfM tracks, FPFH + RANSAC when no estimate exists, scaled trimmed ICP onto the FK-posed
surface, the silhouette term with backend masks, its bootstrap spread, and the start from
one registered still (rotation and position from it, scale from the robot)."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import open3d as o3d

from services.core.geometry import Sim3, sim3_error
from services.reconstruction.align.coarse import coarse_register_fpfh, select_coarse_candidate
from services.reconstruction.align.icp import IcpResult, icp_options, scaled_icp
from services.reconstruction.align.observations import (
    MaskSource,
    ModelObservations,
    RobotPointVote,
    count_seen_through,
    projected_robot_masks,
    vote_robot_points,
)
from services.reconstruction.align.params import RobotAlignParams
from services.reconstruction.align.silhouette import silhouette_refine
from services.reconstruction.align.surface import Matrix4, PosedRobotSurface

RobotAlignStatus = Literal[
    "ok", "no_initial_estimate", "too_few_robot_points", "coarse_failed", "icp_failed"
]
InitialSource = Literal["given", "fpfh", "one_still", "pose_search", "none"]


@dataclass(frozen=True)
class RobotAlignResult:
    """The robot-appearance estimate robot_base_from_sfm (maps SfM points into the robot base
    frame, meters). residual_rms_m: RMS distance of the kept robot points to the posed
    surface; inlier_ratio: share of voted robot points within inlier_threshold_m of it;
    robot_points: points voted robot in the last round; initial: where it started (the
    anchored estimate, one still's, the no-stills pose search's or the coarse FPFH result;
    initial_source says which); spread: RMS change of the estimate over
    bootstrap resamples of the robot points (translation_mm of the robot base origin,
    rotation_deg, scale_percent), how much the few, noisy points pin it down (for an estimate
    refined on image masks: the split-half spread of its silhouette term, see
    grabcut_masks.refine_with_image_masks); mask_agreement_iou: for that estimate, the mean
    IoU of the image masks with the model projected under it (None otherwise)."""

    success: bool
    status: RobotAlignStatus
    reason: str
    robot_base_from_sfm: Sim3 | None = None
    initial: Sim3 | None = None
    initial_source: InitialSource = "none"
    residual_rms_m: float | None = None
    inlier_ratio: float = 0.0
    robot_points: int = 0
    rounds: tuple[dict[str, Any], ...] = ()
    spread: dict[str, float] | None = None
    mask_agreement_iou: float | None = None
    timings_s: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "success": self.success,
            "status": self.status,
            "reason": self.reason,
            "spread": self.spread,
            "mask_agreement_iou": self.mask_agreement_iou,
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
    return rms_spread(errors)


def rms_spread(errors: list[tuple[float, float, float]]) -> dict[str, float]:
    """The RMS of (translation_mm, rotation_deg, scale_error_percent) errors of re-fits against
    an estimate: the spread every uncertainty measure of the robot estimate reports."""
    rms = np.sqrt((np.asarray(errors) ** 2).mean(0))
    return {
        "translation_mm": float(rms[0]),
        "rotation_deg": float(rms[1]),
        "scale_percent": float(rms[2]),
    }


@dataclass
class _Rounds:
    """What the mask -> vote -> ICP rounds carry from one to the next."""

    current: Sim3 | None
    initial: Sim3 | None
    source: InitialSource
    rounds: list[dict[str, Any]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    vote: RobotPointVote | None = None
    icp: IcpResult | None = None
    robot_xyz: npt.NDArray[np.float64] | None = None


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
    started = time.perf_counter()
    if initial is None and masks is None:
        return RobotAlignResult(
            success=False,
            status="no_initial_estimate",
            reason="the robot-appearance method needs an initial estimate (anchoring) or "
            "robot masks from a segmentation backend to find the robot's points",
        )
    state = _Rounds(initial, initial, "given" if initial is not None else "none")
    for r in range(params.rounds):
        failure = _one_round(observations, surface, masks, params, state, r)
        if failure is not None:
            return failure
    assert state.icp is not None and state.vote is not None and state.robot_xyz is not None
    if masks is not None and params.silhouette_views > 0 and math.isfinite(state.icp.residual_rms):
        # Backend masks are evidence of their own: let the silhouettes refine the estimate.
        _refine_by_silhouette(observations, surface, masks, params, state)
    state.timings["total_s"] = time.perf_counter() - started
    if not math.isfinite(state.icp.residual_rms):
        return RobotAlignResult(
            success=False,
            status="icp_failed",
            reason="scaled ICP kept no robot points",
            initial=state.initial,
            initial_source=state.source,
            robot_points=int(state.vote.is_robot.sum()),
            rounds=tuple(state.rounds),
            timings_s=state.timings,
        )
    return _succeeded(surface, params, state)


def _one_round(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    masks: MaskSource | None,
    params: RobotAlignParams,
    state: _Rounds,
    r: int,
) -> RobotAlignResult | None:
    """Round r: mask (backend masks, or the posed model projected with the current estimate),
    vote, start by FPFH + RANSAC when there is no estimate yet, then scaled ICP. Returns the
    infeasible result when the round cannot go on, else None (state updated)."""
    timings = state.timings
    t0 = time.perf_counter()
    round_masks = masks
    if round_masks is None:
        # Later rounds start closer to the truth, so their masks need less slack.
        dilation = params.mask_dilation_px if r == 0 else max(2.0, params.mask_dilation_px / 2)
        round_masks = projected_robot_masks(surface, state.current, dilation)
    state.vote = vote_robot_points(
        observations,
        round_masks,
        vote_ratio=params.vote_ratio,
        min_track_length=params.min_track_length,
    )
    timings[f"vote_{r}_s"] = time.perf_counter() - t0
    robot_xyz = state.robot_xyz = observations.xyz[state.vote.is_robot]
    if len(robot_xyz) < params.min_robot_points:
        return RobotAlignResult(
            success=False,
            status="too_few_robot_points",
            reason=f"only {len(robot_xyz)} reconstructed points on the robot, need "
            f"{params.min_robot_points} (robot out of view, or too little surface detail)",
            initial=state.initial,
            initial_source=state.source,
            robot_points=len(robot_xyz),
            rounds=tuple(state.rounds),
            timings_s=timings,
        )
    if state.current is None:
        failure = _coarse_start(robot_xyz, surface, params, state)
        if failure is not None:
            return failure
    t0 = time.perf_counter()
    icp = scaled_icp(robot_xyz, surface.closest_points, state.current, **icp_options(params))
    timings[f"icp_{r}_s"] = time.perf_counter() - t0
    state.rounds.append(
        {
            "robot_points": len(robot_xyz),
            "icp_iterations": icp.iterations,
            "icp_converged": icp.converged,
            "residual_rms_mm": 1000.0 * icp.residual_rms,
            "kept_fraction": icp.kept_fraction,
            "step_from_previous": sim3_error(icp.sim3, state.current).to_dict(),
        }
    )
    state.icp, state.current = icp, icp.sim3
    return None


def _coarse_start(
    robot_xyz: npt.NDArray[np.float64],
    surface: PosedRobotSurface,
    params: RobotAlignParams,
    state: _Rounds,
) -> RobotAlignResult | None:
    """No estimate yet (backend masks only): FPFH + RANSAC candidates, ranked after ICP.
    Returns the infeasible result when none registers, else None (state starts there)."""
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
    state.timings["coarse_s"] = time.perf_counter() - t0
    if chosen is None:
        return RobotAlignResult(
            success=False,
            status="coarse_failed",
            reason=f"FPFH + RANSAC found no registration of the {len(robot_xyz)} robot points",
            robot_points=len(robot_xyz),
            timings_s=state.timings,
        )
    state.rounds.append(
        {
            "coarse_candidates": len(candidates),
            "coarse_score": score,
            "coarse_voxel_m": chosen.voxel,
            "coarse_scale_factor": chosen.scale_factor,
        }
    )
    state.current, state.initial, state.source = chosen.sim3, chosen.sim3, "fpfh"
    return None


def _refine_by_silhouette(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    masks: MaskSource,
    params: RobotAlignParams,
    state: _Rounds,
) -> None:
    """The silhouette term after the rounds; the ICP result is re-measured at its answer
    (distances, trimmed RMS)."""
    assert state.current is not None and state.icp is not None and state.robot_xyz is not None
    t0 = time.perf_counter()
    state.current, silhouette = silhouette_refine(
        observations, surface, masks, state.current, state.robot_xyz, params
    )
    state.rounds.append({"silhouette": silhouette})
    state.timings["silhouette_s"] = time.perf_counter() - t0
    _, distances = surface.closest_points(state.current.apply(state.robot_xyz))
    trimmed = distances[distances <= np.quantile(distances, params.icp_trim_fraction)]
    state.icp = dataclasses.replace(
        state.icp,
        sim3=state.current,
        distances=distances,
        residual_rms=float(np.sqrt(np.mean(trimmed**2))),
    )


def _succeeded(
    surface: PosedRobotSurface, params: RobotAlignParams, state: _Rounds
) -> RobotAlignResult:
    """The feasible result: inlier ratio and, with bootstrap_resamples, the spread."""
    icp, vote, timings = state.icp, state.vote, state.timings
    assert icp is not None and vote is not None and state.robot_xyz is not None
    inlier_ratio = float((icp.distances <= params.inlier_threshold_m).mean())
    spread = None
    if params.bootstrap_resamples > 0:
        t0 = time.perf_counter()
        spread = bootstrap_spread(
            state.robot_xyz,
            surface,
            state.current,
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
        robot_base_from_sfm=state.current,
        initial=state.initial,
        initial_source=state.source,
        residual_rms_m=icp.residual_rms,
        inlier_ratio=inlier_ratio,
        robot_points=int(vote.is_robot.sum()),
        rounds=tuple(state.rounds),
        spread=spread,
        timings_s=timings,
    )


# --- one still: rotation and position from it, scale from the robot ---------------------------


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


def fit_scale_about_still(
    sfm_from_camera: Matrix4,
    robot_base_from_camera: Matrix4,
    start_scale: float,
    observations: ModelObservations,
    surface: PosedRobotSurface,
    params: RobotAlignParams | None = None,
) -> RobotAlignResult:
    """robot_base_from_sfm with one registered still fixing its rotation and where the still's
    centre goes (its SfM pose vs its calibrated pose in the robot base frame, meters): only
    the scale about that centre is fitted, to the robot's points (voted with the projected
    model, params.rounds rounds), by a bounded 1-D search on their trimmed mean squared
    distance to the posed surface, starting from start_scale. With the rotation fixed by
    hundreds of still inliers, the few noisy points of a plain arm pin one number instead of
    seven. spread: bootstrap of that fit (params.bootstrap_resamples), as sim3_error of the
    refits. Infeasible (too few robot points) is a result."""
    from scipy.optimize import minimize_scalar

    params = params or RobotAlignParams()
    started = time.perf_counter()
    rotation = robot_base_from_camera[:3, :3] @ sfm_from_camera[:3, :3].T
    c_sfm, c_robot = sfm_from_camera[:3, 3], robot_base_from_camera[:3, 3]

    def placed(scale: float) -> Sim3:
        return Sim3(float(scale), rotation, c_robot - scale * rotation @ c_sfm)

    def fit(points: npt.NDArray[np.float64], around: float) -> float:
        def cost(log_scale: float) -> float:
            _, d = surface.closest_points(placed(around * math.exp(log_scale)).apply(points))
            kept = np.sort(d)[: max(1, int(params.icp_trim_fraction * len(d)))]
            return float(np.mean(np.minimum(kept, params.icp_max_correspondence_m) ** 2))

        answer = minimize_scalar(
            cost, bounds=(-0.1, 0.1), method="bounded", options={"xatol": 1e-5}
        )
        return around * math.exp(float(answer.x))

    scale, rounds = float(start_scale), []
    initial = placed(scale)
    robot_xyz = np.zeros((0, 3))
    for r in range(params.rounds):
        dilation = params.mask_dilation_px if r == 0 else max(2.0, params.mask_dilation_px / 2)
        vote = vote_robot_points(
            observations,
            projected_robot_masks(surface, placed(scale), dilation),
            vote_ratio=params.vote_ratio,
            min_track_length=params.min_track_length,
        )
        robot_xyz = observations.xyz[vote.is_robot]
        if len(robot_xyz) < params.min_robot_points:
            return RobotAlignResult(
                success=False,
                status="too_few_robot_points",
                reason=f"only {len(robot_xyz)} reconstructed points on the robot, need "
                f"{params.min_robot_points} to fix the scale about the still",
                initial=initial,
                initial_source="one_still",
                robot_points=len(robot_xyz),
                rounds=tuple(rounds),
            )
        new_scale = fit(robot_xyz, scale)
        rounds.append(
            {
                "scale_about_still": new_scale,
                "robot_points": len(robot_xyz),
                "step": new_scale / scale - 1,
            }
        )
        scale = new_scale
    estimate = placed(scale)
    _, distances = surface.closest_points(estimate.apply(robot_xyz))
    trimmed = distances[distances <= np.quantile(distances, params.icp_trim_fraction)]
    residual = float(np.sqrt(np.mean(trimmed**2)))
    inlier_ratio = float((distances <= params.inlier_threshold_m).mean())
    spread = None
    timings: dict[str, float] = {}
    if params.bootstrap_resamples > 0:
        t0 = time.perf_counter()
        rng = np.random.default_rng(params.seed)
        errors = []
        for _ in range(params.bootstrap_resamples):
            pick = rng.integers(0, len(robot_xyz), len(robot_xyz))
            e = sim3_error(placed(fit(robot_xyz[pick], scale)), estimate)
            errors.append((e.translation_mm, e.rotation_deg, e.scale_error_percent))
        spread = rms_spread(errors)
        timings["bootstrap_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - started
    return RobotAlignResult(
        success=True,
        status="ok",
        reason=f"{len(robot_xyz)} robot points fix the scale about the still, residual "
        f"{1000 * residual:.1f} mm rms, {inlier_ratio:.0%} within "
        f"{1000 * params.inlier_threshold_m:.0f} mm",
        robot_base_from_sfm=estimate,
        initial=initial,
        initial_source="one_still",
        residual_rms_m=residual,
        inlier_ratio=inlier_ratio,
        robot_points=len(robot_xyz),
        rounds=tuple(rounds),
        spread=spread,
        timings_s=timings,
    )
