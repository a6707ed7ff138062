"""Quality gates of reconstruction, alignment, splat training and decomposition: every
threshold in one validated dataclass, and the checks that turn measured values into pass/fail
results with messages a user can act on ("registered fraction 0.42 < 0.80"), before any
planning or rendering compute is spent."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

from services.core.geometry import Sim3Error
from services.reconstruction.align.anchor import AnchorResult
from services.reconstruction.align.appearance import RobotAlignResult
from services.reconstruction.align.observations import RobotVisibility
from services.reconstruction.sfm import SfmReport


@dataclass(frozen=True)
class QualityGates:
    """Thresholds a reconstruction must meet (pixels, millimetres, degrees, percent).

    min_registered_fraction: registered frames / sampled frames.
    min_registered_frames: registered frames at all: splat training holds some out, and a
        handful of views cannot constrain a workspace (checked before any training).
    max_reprojection_error_px: mean SfM reprojection error.
    max_alignment_residual_mm: RMS distance of the robot points to the posed robot surface.
    min_inlier_ratio: share of the robot points within the inlier distance of the surface.
    min_anchor_inlier_ratio: absolute-pose inliers / 2D-3D matches over the stills.
    max_anchor_reprojection_px: RMS reprojection error of the stills' inliers after the fit.
    max_disagreement_mm / _deg / _scale_percent: between the anchoring and robot-appearance
        estimates, measured in the robot base frame (see services.core.geometry.sim3_error).
    disagreement_sigmas: each disagreement threshold grows to this many times the
        robot-appearance estimate's uncertainty (cross_check_uncertainty: its bootstrap
        spread, the scale no tighter than its translation spread over the robot's reach)
        when that is larger. A plain white arm gives so few, noisy SfM points that its
        estimate is 4-15 mm / 0.5-1.5 deg / 0.3-1.7 % off (measured, spread 6.5-10.8 mm /
        1.2-1.3 deg) while anchoring stays near 2 mm; a still registered into the wrong
        place moves the estimates apart by decimetres or degrees. Measured disagreement /
        uncertainty: up to 2.7 by the bootstrap alone, 1.57 as judged (README "Alignment
        cross-check gates").
    few_point_robot_points / few_point_uncertainty_mm / _deg / _percent: a cross-check built on
        fewer robot points than this (textured arms gave 900-930 in the sweep, plain ones
        240-330) is no more certain than these, whatever its bootstrap says: the plain arms'
        cross-checks stood 4.6-15.7 mm / 0.53-1.54 deg / 0.34-1.74 % from a good anchor, up
        to 2.7x their bootstrap spread; with these floors the worst measured disagreement is
        1.57 uncertainties (a 1.9x margin at 3), and 30 mm / 3 deg / 3 % still refuse a still
        registered decimetres off.
    min_robot_points: reconstructed points found on the robot (0: not checked). A textured
        arm gave about 1,400 in a 48-frame capture, a plain white one 170-420; a capture
        that missed the robot none, or a few of clutter.
    require_cross_check: fail when only one estimate exists (else the disagreement gates
        are reported as not measured and pass).
    max_robot_spread_mm / _deg / _percent: when the robot-appearance estimate is the answer
        (anchoring failed), its uncertainty (bootstrap spread; the scale no tighter than the
        translation spread over the robot's reach, cross_check_uncertainty) must stay below
        these, the bound a textured arm's estimate must meet (issue 16: 3 mm / 0.3 deg /
        0.3 %): one whose own one-sigma uncertainty exceeds the bound cannot be trusted to
        meet it. Measured on bench/fidelity.py's 16 textured no-stills cases (run 3, seed 0):
        the 7 within the bound had 1.1-1.6 mm / 0.12-0.28 deg / 0.13-0.32 %, the 7 outside
        1.0-2.9 mm / 0.14-0.42 deg / 0.18-0.54 %; these thresholds refuse 4 of the 7 outside
        (xarm7 brick_tiles and rolling_shutter, panda phone_bitrate and rolling_shutter) and
        1 of the 7 within (panda drift_noise_bitrate, scale 0.32 %); 5 mm / 0.5 deg before
        refused none of them. A plain white arm measured 8-10 mm / 1.1-1.4 deg with 14-32 mm
        of actual error.
    min_mask_agreement_iou: when the robot-appearance estimate was refined on GrabCut masks of
        the frames (no learned model), the mean IoU of those masks with the robot model
        projected under the final estimate (measured 0.95 on a plain white xArm7 against a
        wooden table; masks that bled into the background or an estimate they could not fix
        stay lower).
    min_splat_psnr_db: the trained splat's held-out PSNR (dB); below it the splat cannot
        render the workspace recognisably (a capture that failed).
    max_background_near_robot_fraction: a decomposed background may keep at most this share
        of its Gaussians within 1 cm of the posed robot (more: the alignment is off).
    """

    min_registered_fraction: float = 0.8
    min_registered_frames: int = 12
    max_reprojection_error_px: float = 1.5
    max_alignment_residual_mm: float = 6.0
    min_inlier_ratio: float = 0.5
    min_anchor_inlier_ratio: float = 0.3
    max_anchor_reprojection_px: float = 3.0
    max_disagreement_mm: float = 10.0
    max_disagreement_deg: float = 1.5
    max_disagreement_scale_percent: float = 1.5
    disagreement_sigmas: float = 3.0
    few_point_robot_points: int = 600
    few_point_uncertainty_mm: float = 10.0
    few_point_uncertainty_deg: float = 1.0
    few_point_uncertainty_percent: float = 1.0
    min_robot_points: int = 30
    require_cross_check: bool = False
    max_robot_spread_mm: float = 3.0
    max_robot_spread_deg: float = 0.3
    max_robot_spread_percent: float = 0.3
    min_mask_agreement_iou: float = 0.85
    min_splat_psnr_db: float = 18.0
    max_background_near_robot_fraction: float = 0.01
    # Frames SfM registered off the camera's path (dropped before splat training and
    # alignment, see services.reconstruction.sfm.trajectory_jumps) over the frames it
    # registered; more means SfM matched a repetitive texture to the wrong place and the rest
    # is suspect. Checked by services.reconstruction.run.misregistration_gate.
    max_misregistered_fraction: float = 0.1

    def __post_init__(self) -> None:
        if not 0.0 <= self.max_misregistered_fraction <= 1.0:
            raise ValueError("max_misregistered_fraction must be in [0, 1]")
        for name in (
            "min_registered_fraction",
            "min_inlier_ratio",
            "min_anchor_inlier_ratio",
            "min_mask_agreement_iou",
        ):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1]")
        if self.min_registered_frames < 2:
            raise ValueError("min_registered_frames must be at least 2")
        if not 0.0 <= self.max_background_near_robot_fraction <= 1.0:
            raise ValueError("max_background_near_robot_fraction must be in [0, 1]")
        if self.min_robot_points < 0:
            raise ValueError("min_robot_points must be >= 0")
        if self.few_point_robot_points < 0:
            raise ValueError("few_point_robot_points must be >= 0")
        for name in (
            "max_reprojection_error_px",
            "max_alignment_residual_mm",
            "max_anchor_reprojection_px",
            "max_disagreement_mm",
            "max_disagreement_deg",
            "max_disagreement_scale_percent",
            "disagreement_sigmas",
            "few_point_uncertainty_mm",
            "few_point_uncertainty_deg",
            "few_point_uncertainty_percent",
            "max_robot_spread_mm",
            "max_robot_spread_deg",
            "max_robot_spread_percent",
            "min_splat_psnr_db",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class GateResult:
    """One gate: the measured value (None when it could not be measured), the threshold, the
    direction ("min": value must be >= threshold, "max": <=), whether it passed, and a
    message saying what was found and what it means."""

    name: str
    value: float | None
    threshold: float
    kind: Literal["min", "max"]
    passed: bool
    message: str

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _gate(
    name: str,
    label: str,
    value: float | None,
    threshold: float,
    kind: Literal["min", "max"],
    *,
    fmt: str = ".2f",
    unit: str = "",
    hint: str = "",
    missing: str | None = None,
    missing_passes: bool = False,
) -> GateResult:
    """A gate result; `missing` is the message when value is None (passes if missing_passes)."""
    if value is None or not math.isfinite(value):
        message = missing or f"{label} was not measured"
        return GateResult(name, None, threshold, kind, missing_passes, message)
    passed = value >= threshold if kind == "min" else value <= threshold
    op = (">=" if passed else "<") if kind == "min" else ("<=" if passed else ">")
    message = f"{label} {value:{fmt}}{unit} {op} {threshold:{fmt}}{unit}"
    if not passed and hint:
        message += f": {hint}"
    return GateResult(name, float(value), threshold, kind, passed, message)


def check_reconstruction_gates(
    gates: QualityGates,
    *,
    sfm: SfmReport | None = None,
    anchor: AnchorResult | None = None,
    robot: RobotAlignResult | None = None,
    disagreement: Sim3Error | None = None,
    robot_is_final: bool = False,
    robot_points_seen: int | None = None,
    robot_visibility: RobotVisibility | None = None,
    robot_reach_m: float | None = None,
) -> list[GateResult]:
    """Every applicable gate, in pipeline order: SfM (when `sfm` is given), an alignment
    exists, the robot is in view (robot_points_seen: reconstructed points on the posed robot
    under the anchored estimate, when there is one; else the robot method's voted points),
    each method's own quality (when it succeeded), the robot estimate's spread when
    it is the answer (`robot_is_final`: anchoring failed), and the disagreement between
    the two estimates (when both exist; `disagreement` = sim3_error(robot, anchor)).
    robot_visibility (the posed robot under the best estimate there is, projected into the
    frames) lets the robot-points gate say whether the robot is out of view or in view with
    too few features; robot_reach_m (PosedRobotSurface.reach_m) bounds the cross-check's scale
    uncertainty by its translation spread (cross_check_uncertainty)."""
    out: list[GateResult] = []
    if sfm is not None:
        out.extend(sfm_gates(gates, sfm))
    if anchor is not None or robot is not None:
        out.append(_estimate_gate(anchor, robot))
    # A robot method that never ran (no start: the uploaded stills did not register) counted
    # no points; its 0 would tell the user the robot is missing and to upload the stills they
    # uploaded (bench/fidelity.py brick_tiles). The estimate gate names the stills' reasons.
    robot_ran = robot is not None and robot.status != "no_initial_estimate"
    if (robot_ran or robot_points_seen is not None) and gates.min_robot_points > 0:
        out.append(_robot_points_gate(gates, robot, robot_points_seen, robot_visibility, anchor))
    if anchor is not None and anchor.success:
        out.extend(_anchor_gates(gates, anchor))
    if robot is not None and robot.success:
        out.extend(_robot_fit_gates(gates, robot))
    if robot_is_final and robot is not None and robot.success and robot.spread:
        out.extend(_robot_spread_gates(gates, robot, anchor, robot_reach_m))
    refined_on_masks = robot is not None and robot.mask_agreement_iou is not None
    if robot_is_final and robot is not None and robot.success and refined_on_masks:
        out.append(_mask_agreement_gate(gates, robot))
    both = anchor is not None and anchor.success and robot is not None and robot.success
    if both and disagreement is None:
        raise ValueError("both estimates exist: pass their disagreement")
    out.extend(
        _disagreement_gates(gates, robot, disagreement if both else None, both, robot_reach_m)
    )
    return out


def robot_estimate_passes(
    gates: QualityGates, robot: RobotAlignResult, reach_m: float | None = None
) -> bool:
    """Whether the robot-appearance estimate would stand alone: it succeeded and its own fit
    and spread gates pass (what decides whether refining it on image masks is worth it)."""
    if not robot.success:
        return False
    checks = _robot_fit_gates(gates, robot)
    if robot.spread:
        checks += _robot_spread_gates(gates, robot, None, reach_m)
    return all(g.passed for g in checks)


def sfm_gates(gates: QualityGates, sfm: SfmReport) -> list[GateResult]:
    """Registered frames (count and fraction) and the mean reprojection error."""
    return [
        _gate(
            "registered_frames",
            "registered frames",
            sfm.registered,
            gates.min_registered_frames,
            "min",
            fmt="d",
            hint="the capture is too short: film 20-30 s around the workspace",
        ),
        _gate(
            "registered_fraction",
            "registered fraction",
            sfm.registered_fraction,
            gates.min_registered_fraction,
            "min",
            hint=f"only {sfm.registered} of {sfm.frames} frames registered; film slower, "
            "with more overlap between views and more texture in the scene",
        ),
        _gate(
            "reprojection_error_px",
            "mean reprojection error",
            sfm.mean_reprojection_error_px,
            gates.max_reprojection_error_px,
            "max",
            unit=" px",
            hint="the camera intrinsics or the frames are inconsistent (rolling shutter, "
            "zoom or focus changes during the capture?)",
            missing="mean reprojection error not measured: SfM built no model",
        ),
    ]


def _estimate_gate(anchor: AnchorResult | None, robot: RobotAlignResult | None) -> GateResult:
    """At least one of the methods that ran produced an estimate."""
    methods = [m for m in (anchor, robot) if m is not None]
    succeeded = sum(bool(m.success) for m in methods)
    reasons = "; ".join(m.reason for m in methods if not m.success)
    return GateResult(
        "alignment_estimate",
        float(succeeded),
        1.0,
        "min",
        succeeded >= 1,
        f"{succeeded} of {len(methods)} alignment methods succeeded"
        + (f" ({reasons})" if reasons else ""),
    )


def _robot_points_gate(
    gates: QualityGates,
    robot: RobotAlignResult | None,
    robot_points_seen: int | None,
    visibility: RobotVisibility | None,
    anchor: AnchorResult | None,
) -> GateResult:
    """The robot is in the capture: enough reconstructed points on it."""
    # The robot must be in the capture even when the stills anchor the model: its
    # appearance is the cross-check and its Gaussians become the robot's splats.
    anchored = anchor is not None and anchor.success
    return _gate(
        "robot_points",
        "reconstructed points on the robot",
        robot_points_seen if robot_points_seen is not None else robot.robot_points,
        gates.min_robot_points,
        "min",
        fmt="d",
        hint=robot_view_hint(visibility, anchored),
    )


def robot_view_hint(visibility: RobotVisibility | None, anchored: bool) -> str:
    """Why the robot gave too few points, from where its projection falls: not in view (it
    projects into under half the frames, or the frames show the scene behind where it should
    stand), or in view with too few features (then: the stills, or closer filming when the
    stills already anchor the model); without any estimate, both are named. Only an anchored
    estimate says where the robot stands: a placement found without stills (the pose search)
    can be wrong, and then the frames show the scene behind it though the robot is in view
    (fidelity run 4, panda plain rolling_shutter: 51 of 76 features "behind" a robot filmed
    in every frame), so without anchoring both causes are named, with the numbers."""
    film = "film the robot too, from all sides, at its capture joints"
    if visibility is None:
        return (
            "the robot was not found: it is out of view, or in view but gives too few features "
            "to locate it (upload the deployment-camera stills)"
        )
    where = (
        f"the robot model projects into {visibility.frames_in_view} of {visibility.frames} frames"
    )
    missed = not visibility.in_view or visibility.seen_through_fraction >= 0.5
    if missed and not anchored:
        return (
            f"the robot was not located: under the best placement found without stills {where} "
            f"and {visibility.seen_through} of the {visibility.inside} features there lie behind "
            "it, so either the video does not show the robot or that placement is wrong (a plain "
            "or sparsely textured robot gives too few features to place it): upload the "
            f"deployment-camera stills, and {film}"
        )
    if not visibility.in_view:
        return f"the robot is not in view ({where}): {film}"
    if visibility.seen_through_fraction >= 0.5:
        return (
            f"the robot is not in view: {where}, but {visibility.seen_through} of the "
            f"{visibility.inside} features there lie behind it (the video shows the scene where "
            f"the robot should stand): {film}"
        )
    advice = (
        "film it closer, slower and from all sides"
        if anchored
        else "upload the deployment-camera stills"
    )
    return (
        f"the robot is in view but gives too few features to locate it ({where}; "
        f"{visibility.seen_through} of the {visibility.inside} features there lie behind it): "
        f"{advice}"
    )


def _anchor_gates(gates: QualityGates, anchor: AnchorResult) -> list[GateResult]:
    """The stills' inlier ratio and reprojection error after the fit."""
    return [
        _gate(
            "anchor_inlier_ratio",
            "deployment-still inlier ratio",
            anchor.inlier_ratio,
            gates.min_anchor_inlier_ratio,
            "min",
            hint="the stills match the model poorly; retake them with the robot at the "
            "capture joints and the scene unchanged",
        ),
        _gate(
            "anchor_reprojection_px",
            "deployment-still reprojection error",
            anchor.reprojection_rms_px,
            gates.max_anchor_reprojection_px,
            "max",
            unit=" px",
            hint="the camera calibration in the manifest does not fit the stills",
        ),
    ]


def _robot_fit_gates(gates: QualityGates, robot: RobotAlignResult) -> list[GateResult]:
    """How well the robot's points fit the posed robot model: residual and inlier ratio. For an
    estimate the no-stills pose search started, a bad fit first means the search settled on
    the wrong pose (a plain arm's few features: bench/fidelity.py's plain Panda with shadows
    ended 312 mm / 157 deg off with a 15.9 mm residual), so the hints say that before doubting
    the capture joints."""
    residual_mm = None if robot.residual_rms_m is None else 1000.0 * robot.residual_rms_m
    joints = "check capture_joint_positions and that the robot did not move"
    if robot.initial_source == "pose_search":
        searched = (
            f"the pose search found no pose that fits the robot's {robot.robot_points} "
            "reconstructed points (too few features on it: a plain arm?): upload both "
            "deployment-camera stills; otherwise "
        )
        residual_hint = f"the reconstructed robot does not fit the robot model: {searched}{joints}"
        inlier_hint = (
            f"too few reconstructed robot points lie on the posed robot model: {searched}{joints}"
        )
    else:
        residual_hint = (
            f"the reconstructed robot does not fit the robot model at the capture joints; {joints}"
        )
        inlier_hint = "too few reconstructed robot points lie on the posed robot model"
    return [
        _gate(
            "alignment_residual_mm",
            "robot alignment residual",
            residual_mm,
            gates.max_alignment_residual_mm,
            "max",
            fmt=".1f",
            unit=" mm",
            hint=residual_hint,
        ),
        _gate(
            "alignment_inlier_ratio",
            "robot alignment inlier ratio",
            robot.inlier_ratio,
            gates.min_inlier_ratio,
            "min",
            hint=inlier_hint,
        ),
    ]


def _robot_spread_gates(
    gates: QualityGates,
    robot: RobotAlignResult,
    anchor: AnchorResult | None,
    reach_m: float | None = None,
) -> list[GateResult]:
    """The robot-appearance estimate's uncertainty when it is the answer: its bootstrap spread
    in translation and rotation, its scale no tighter than the translation spread over the
    robot's reach (cross_check_uncertainty); the hint names the stills that did not register
    and why (their own reasons), else asks for the stills."""
    failed = [s for s in anchor.stills if not s.success] if anchor is not None else []
    if failed:
        hint = "the robot-appearance estimate is too uncertain to use alone; " + "; ".join(
            s.reason for s in failed
        )
    else:
        hint = (
            "the robot-appearance estimate is too uncertain to use alone; upload both "
            "deployment-camera stills, or film a robot with more surface detail"
        )
    spread = cross_check_uncertainty(robot.spread, reach_m)
    what = "robot-appearance spread"
    # An estimate no registered still started (pose search, FPFH) whose points did not stand
    # alone and that was refined on GrabCut masks of the frames, on few robot points (a plain
    # arm): neither the bootstrap nor the mask restarts see its bias (bench/fidelity.py: a
    # plain xArm7 with shadows passed every other gate 7.7 mm / 0.91 deg off), so it is no
    # more certain than its class floor, which these gates do not accept.
    searched = robot.initial_source in ("pose_search", "fpfh")
    on_masks = robot.mask_agreement_iou is not None
    floor = few_point_floor(gates, robot) if searched and on_masks else {}
    if floor:
        spread = {k: max(spread.get(k, 0.0), v) for k, v in floor.items()}
        what = (
            f"robot-appearance uncertainty ({robot.robot_points} robot points, no registered "
            "still, refined on GrabCut masks)"
        )
    return [
        _gate(
            "robot_spread_mm",
            what,
            spread.get("translation_mm"),
            gates.max_robot_spread_mm,
            "max",
            fmt=".1f",
            unit=" mm",
            hint=hint,
        ),
        _gate(
            "robot_spread_deg",
            what,
            spread.get("rotation_deg"),
            gates.max_robot_spread_deg,
            "max",
            unit=" deg",
            hint=hint,
        ),
        _gate(
            "robot_spread_percent",
            f"{what} in scale",
            spread.get("scale_percent"),
            gates.max_robot_spread_percent,
            "max",
            unit=" %",
            hint=hint,
            missing=f"{what} in scale not measured (no scale in the bootstrap)",
            missing_passes=True,
        ),
    ]


def _mask_agreement_gate(gates: QualityGates, robot: RobotAlignResult) -> GateResult:
    """The GrabCut masks the estimate was refined on agree with the model it places."""
    return _gate(
        "mask_agreement_iou",
        "image-mask agreement (IoU)",
        robot.mask_agreement_iou,
        gates.min_mask_agreement_iou,
        "min",
        hint="the robot's outline in the frames does not match the robot model placed by the "
        "estimate (low contrast against the background?): upload the deployment-camera stills",
    )


def cross_check_uncertainty(
    spread: dict[str, float] | None,
    reach_m: float | None = None,
    floor: dict[str, float] | None = None,
) -> dict[str, float]:
    """How uncertain the robot-appearance estimate is, per component (translation_mm,
    rotation_deg, scale_percent), from its bootstrap `spread`: translation and rotation as the
    spread says; the scale no tighter than the translation spread over the robot's reach
    (reach_m: a scale error s moves the arm's far end by s x reach), whatever the bootstrap
    says. Why: the bootstrap resamples the same points with replacement, so every refit keeps
    the same lever arm and the same systematic offsets (a plain arm's 120-280 points sit on a
    few edges and links, a median 3.4 mm off its surface); the scale, which only the points'
    extent along the arm pins, then reads far too certain. Measured on the plain Panda:
    spread 10.8 mm / 1.32 deg / 0.39 % against an actual error of 14.9 mm / 1.51 deg /
    1.69 %; 10.8 mm over its 0.84 m reach is 1.29 %. `floor` (per key): the least uncertainty
    of the estimate's appearance class (few_point_floor). Empty without a spread."""
    if not spread:
        return {}
    out = dict(spread)
    translation = spread.get("translation_mm")
    if reach_m is not None and reach_m > 0 and translation is not None:
        # mm over m: (t / 1000) / reach x 100 percent.
        lever = translation / (10.0 * reach_m)
        out["scale_percent"] = max(spread.get("scale_percent", 0.0), lever)
    for key, least in (floor or {}).items():
        out[key] = max(out.get(key, 0.0), least)
    return out


def few_point_floor(gates: QualityGates, robot: RobotAlignResult | None) -> dict[str, float]:
    """The least uncertainty of a cross-check built on fewer than few_point_robot_points robot
    points (a plain arm's: its bootstrap spread measured up to 2.7x below its actual error);
    empty for one built on more."""
    if robot is None or robot.robot_points >= gates.few_point_robot_points:
        return {}
    return {
        "translation_mm": gates.few_point_uncertainty_mm,
        "rotation_deg": gates.few_point_uncertainty_deg,
        "scale_percent": gates.few_point_uncertainty_percent,
    }


def _disagreement_gates(
    gates: QualityGates,
    robot: RobotAlignResult | None,
    disagreement: Sim3Error | None,
    both: bool,
    reach_m: float | None = None,
) -> list[GateResult]:
    """Anchoring vs robot appearance (`both`: each succeeded; then `disagreement` is theirs),
    each threshold widened to disagreement_sigmas x the robot estimate's uncertainty
    (cross_check_uncertainty) when that is larger; not measured (passing unless
    require_cross_check) with only one estimate. The anchored estimate's own error is in the
    floor (measured 0.8-2.3 mm / 0.04-0.10 deg / 0.03-0.06 %); its camera residuals do not
    widen the check, or a still registered into the wrong place would excuse itself."""
    out: list[GateResult] = []
    missing = "not measured: only one alignment estimate exists"
    values = (
        (None, None, None)
        if not both or disagreement is None
        else (
            disagreement.translation_mm,
            disagreement.rotation_deg,
            disagreement.scale_error_percent,
        )
    )
    spread = robot.spread if both and robot is not None and robot.spread else {}
    class_floor = few_point_floor(gates, robot) if spread else {}
    uncertainty = cross_check_uncertainty(spread, reach_m, class_floor)
    lever = cross_check_uncertainty(spread, reach_m)
    for name, label, value, floor, unit, fmt, key in (
        ("disagreement_mm", "alignment disagreement", values[0], gates.max_disagreement_mm,
         " mm", ".1f", "translation_mm"),
        ("disagreement_deg", "alignment disagreement", values[1], gates.max_disagreement_deg,
         " deg", ".2f", "rotation_deg"),
        ("disagreement_scale_percent", "alignment scale disagreement", values[2],
         gates.max_disagreement_scale_percent, " %", ".2f", "scale_percent"),
    ):  # fmt: skip
        hint = "the anchoring and robot-appearance estimates disagree; one of them is wrong"
        threshold = floor
        sigma = uncertainty.get(key)
        measured = spread.get(key)
        what = "bootstrap spread"
        if sigma is not None and measured is not None and sigma > lever.get(key, sigma):
            what = (
                f"least uncertainty with {robot.robot_points} robot points (fewer than "
                f"{gates.few_point_robot_points}; bootstrap {measured:{fmt}}{unit})"
            )
        elif sigma is not None and measured is not None and sigma > measured:
            what = (
                f"translation spread over the robot's {reach_m:.2f} m reach (bootstrap "
                f"{measured:{fmt}}{unit})"
            )
        if sigma is not None and gates.disagreement_sigmas * sigma > floor:
            # The robot estimate itself is this uncertain: a tighter check would only flag
            # its noise. Say so, so a reader knows the cross-check was weak.
            threshold = gates.disagreement_sigmas * sigma
            hint += f" (threshold widened from {floor:{fmt}}{unit} by the robot estimate's {what})"
        gate = _gate(
            name,
            label,
            value,
            threshold,
            "max",
            fmt=fmt,
            unit=unit,
            hint=hint,
            missing=missing,
            missing_passes=not gates.require_cross_check,
        )
        if gate.passed and threshold > floor:
            gate = dataclasses.replace(
                gate,
                message=gate.message
                + f" (widened from {floor:{fmt}}{unit}: {gates.disagreement_sigmas:g} x the "
                f"robot estimate's {what} {sigma:{fmt}}{unit}; a weak cross-check)",
            )
        out.append(gate)
    return out


def check_splat_gates(gates: QualityGates, heldout_psnr_db: float | None) -> list[GateResult]:
    """The trained splat explains views it never saw (held-out PSNR, dB); passes when there
    were no held-out views to measure it on."""
    return [
        _gate(
            "splat_heldout_psnr_db",
            "splat held-out PSNR",
            heldout_psnr_db,
            gates.min_splat_psnr_db,
            "min",
            fmt=".1f",
            unit=" dB",
            hint="the capture does not explain unseen views; film more slowly with more overlap",
            missing="splat held-out PSNR not measured: no held-out views",
            missing_passes=True,
        )
    ]


def check_decomposition_gates(
    gates: QualityGates, background_near_robot_fraction: float
) -> list[GateResult]:
    """The robot left the background: at most max_background_near_robot_fraction of the
    background's Gaussians lie within 1 cm of the posed robot."""
    near, limit = background_near_robot_fraction, gates.max_background_near_robot_fraction
    passed = not near > limit  # as the adapter checked it: NaN passes
    message = f"{near:.1%} of the background lies within 1 cm of the robot (limit {limit:.0%})" + (
        "" if passed else ": the alignment is off"
    )
    return [
        GateResult("background_near_robot_fraction", float(near), limit, "max", passed, message)
    ]


def failed_gates(results: list[GateResult]) -> list[GateResult]:
    return [g for g in results if not g.passed]


def failure_message(results: list[GateResult]) -> str:
    """The failed gates' messages joined by "; " (empty when all passed)."""
    return "; ".join(g.message for g in results if not g.passed)
