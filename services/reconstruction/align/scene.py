"""The align stage's decision: SIM(3) from the SfM frame to the robot base frame by anchoring
and by robot appearance, the start the robot method runs from, the cross-check between the two
estimates, the gates and the final status; and the aligned COLMAP model on disk."""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from services.core.geometry import Sim3, Sim3Error, sim3_error
from services.core.manifest import WorkspaceManifest
from services.reconstruction.align.anchor import (
    AnchorParams,
    AnchorResult,
    DeploymentStill,
    StillRegistration,
    anchor_to_deployment_cameras,
    deployment_stills,
)
from services.reconstruction.align.appearance import (
    RobotAlignResult,
    align_by_robot_appearance,
    fit_scale_about_still,
    initial_from_one_still,
)
from services.reconstruction.align.gates import (
    GateResult,
    QualityGates,
    check_reconstruction_gates,
    robot_estimate_passes,
)
from services.reconstruction.align.grabcut_masks import (
    refine_scale_on_image_masks,
    refine_with_image_masks,
)
from services.reconstruction.align.observations import (
    MaskSource,
    ModelObservations,
    RobotVisibility,
    robot_visibility,
)
from services.reconstruction.align.params import RobotAlignParams
from services.reconstruction.align.pose_search import search_robot_pose, support_height
from services.reconstruction.align.surface import PosedRobotSurface
from services.reconstruction.sfm import require_pycolmap

log = logging.getLogger(__name__)

AlignmentStatus = Literal["ok", "sfm_failed", "no_estimate", "gate_failed"]
AlignmentMethod = Literal["anchoring", "robot_appearance"]
StartSource = Literal["given", "one_still", "pose_search"]


@dataclass(frozen=True)
class AlignmentResult:
    """The align stage's outcome. robot_base_from_sfm: the chosen estimate (maps SfM points
    into the robot base frame, meters) from `method`; anchor / robot: each method's own
    result (None when it did not run); disagreement: robot-appearance vs anchoring, in the
    robot base frame; gates: every quality gate; success only when all passed;
    visibility: where the robot falls in the frames under the best estimate there was,
    measured only when too few points were found on it (None otherwise)."""

    success: bool
    status: AlignmentStatus
    reason: str
    robot_base_from_sfm: Sim3 | None
    method: AlignmentMethod | None
    anchor: AnchorResult | None
    robot: RobotAlignResult | None
    disagreement: Sim3Error | None
    gates: tuple[GateResult, ...]
    timings_s: dict[str, float] = field(default_factory=dict)
    visibility: RobotVisibility | None = None

    @property
    def failed_gates(self) -> list[GateResult]:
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
            "visibility": None if self.visibility is None else self.visibility.to_dict(),
        }


@dataclass(frozen=True)
class AlignmentStart:
    """Where the robot-appearance method starts: `estimate` (robot_base_from_sfm, None when
    nothing gave one) and its source: "given" (the anchored estimate, or none), "one_still"
    (initial_from_one_still) or "pose_search" (search_robot_pose); `info`: what that search
    saw (None for "given"); still: the one registered still ("one_still")."""

    estimate: Sim3 | None
    source: StartSource
    info: dict[str, Any] | None = None
    still: StillRegistration | None = None


@dataclass(frozen=True)
class CrossCheck:
    """The anchored estimate checked against the capture and the robot method.
    robot_points_seen: reconstructed points on the posed robot under the anchored estimate
    (None without one); disagreement: robot-appearance vs anchoring (None unless both)."""

    robot_points_seen: int | None
    disagreement: Sim3Error | None


def align_scene_to_robot(
    sfm_result,
    manifest: WorkspaceManifest,
    stills: Mapping[str, str | Path | None] | Sequence[Any] = (),
    *,
    robot=None,
    anchor_params: AnchorParams | None = None,
    robot_params: RobotAlignParams | None = None,
    gates: QualityGates | None = None,
    masks: MaskSource | None = None,
    out_dir: str | Path | None = None,
) -> AlignmentResult:
    """SIM(3) from the SfM frame to the robot base frame (meters) by both methods.

    `stills`: {"fixed": path, "wrist": path} (either may be missing) or DeploymentStill
    objects; they are anchored into the model first (anchor.anchor_to_deployment_cameras).
    The robot-appearance method then starts where choose_start says. The final estimate is
    the anchored one when it exists: calibrated cameras and hundreds of reprojection residuals
    pin it to 1-2 mm (measured), while the robot's SfM points are few and noisy (1-8 mm on a
    textured arm, 6-30 mm on a plain white one); the robot-appearance estimate stands in when
    anchoring fails (gated on its bootstrap spread) and, when both exist, their disagreement is
    gated (cross_check). `gates` (QualityGates) decide success; out_dir, when given, receives
    alignment.json. Infeasible is a result (status, reason with the failed gates' messages);
    only misuse raises."""
    gates = gates or QualityGates()
    started = time.perf_counter()
    timings: dict[str, float] = {}
    if not sfm_result.success:
        return _write_report(_sfm_failed(sfm_result, gates), out_dir)
    still_list = _deployment_still_list(manifest, stills, robot)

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
        # The stills' features are extracted as the model's frames were.
        peak = sfm_result.report.sift_peak_threshold
        anchor = anchor_to_deployment_cameras(
            model, sfm_result.database_path, still_list,
            anchor_params or AnchorParams(sift_peak_threshold=peak),
        )  # fmt: skip
        timings["anchor_s"] = time.perf_counter() - t0
    anchored = anchor.robot_base_from_sfm if anchor is not None and anchor.success else None
    start = choose_start(
        observations, surface, manifest, anchor, still_list, masks, robot_params, timings
    )
    t0 = time.perf_counter()
    robot_result = _robot_estimate(observations, surface, start, masks, robot_params)
    timings["robot_s"] = time.perf_counter() - t0
    params = robot_params or RobotAlignParams()
    image_dir = getattr(sfm_result, "image_dir", None)
    if (
        anchored is None
        and masks is None
        and start.source == "pose_search"
        and robot_result.success
        and not robot_estimate_passes(gates, robot_result, surface.reach_m)
        and params.image_masks
        and image_dir is not None
    ):
        # No stills: the robot's few SfM points leave it 6-30 mm off on a plain arm (its
        # spread gate says so); its outline in the frames (GrabCut seeded by the projected
        # model) pins it. An estimate that passes its own gates (a textured arm's ~1,500
        # points) is kept as it is: GrabCut costs ~50 s there and decals mislead it.
        t0 = time.perf_counter()
        refined = dataclasses.replace(
            refine_with_image_masks(
                observations, surface, robot_result.robot_base_from_sfm, image_dir, params
            ),
            initial_source="pose_search",
        )
        robot_result = _keep_if_masks_agree(robot_result, refined, gates)
        timings["image_masks_s"] = time.perf_counter() - t0
    one_still = start.source == "one_still" and start.still is not None
    if anchored is None and masks is None and one_still and params.image_masks and image_dir:
        # The still fixes all but the scale; the robot's outline fixes the scale better than
        # its few SfM points on a plain arm (0.39 % off: 5.2 mm at the base, measured).
        t0 = time.perf_counter()
        refined = refine_scale_on_image_masks(
            observations,
            surface,
            robot_result,
            start.still.sfm_from_camera,
            start.still.robot_base_from_camera,
            image_dir,
            params,
        )
        robot_result = _keep_if_masks_agree(robot_result, refined, gates)
        timings["image_masks_s"] = time.perf_counter() - t0

    check = cross_check(observations, surface, anchored, robot_result, robot_params)
    visibility = _visibility_if_few_points(
        observations, surface, anchored, robot_result, start, check, gates
    )
    if anchored is not None:
        final, method = anchored, "anchoring"
    elif robot_result.success:
        final, method = robot_result.robot_base_from_sfm, "robot_appearance"
    else:
        final, method = None, None
    checked = tuple(
        check_reconstruction_gates(
            gates,
            sfm=sfm_result.report,
            anchor=anchor,
            robot=robot_result,
            disagreement=check.disagreement,
            robot_is_final=method == "robot_appearance",
            robot_points_seen=check.robot_points_seen,
            robot_visibility=visibility,
            robot_reach_m=surface.reach_m,
        )
    )
    timings["total_s"] = time.perf_counter() - started
    status, reason = alignment_status(final, method, checked, robot_result, start, check, anchor)
    result = AlignmentResult(
        success=status == "ok",
        status=status,
        reason=reason,
        robot_base_from_sfm=final,
        method=method,
        anchor=anchor,
        robot=robot_result,
        disagreement=check.disagreement,
        gates=checked,
        timings_s=timings,
        visibility=visibility,
    )
    return _write_report(result, out_dir)


def _keep_if_masks_agree(
    before: RobotAlignResult, refined: RobotAlignResult, gates: QualityGates
) -> RobotAlignResult:
    """The estimate refined on GrabCut masks when those masks agree with it (IoU at least
    gates.min_mask_agreement_iou), else the estimate it started from, judged by its own gates.
    GrabCut finds a plain arm's outline (IoU 0.93-0.95 on the plain capture of bench/align.py)
    but is misled by decals: IoU 0.67-0.79 on the decal-textured e2e captures, whose feature
    points alone already give 1-4 mm."""
    iou = refined.mask_agreement_iou
    if refined.robot_base_from_sfm is not None and iou is not None:
        if iou >= gates.min_mask_agreement_iou:
            return refined
        log.info(
            "align: GrabCut masks disagree with the refined estimate (IoU %.2f < %.2f); "
            "keeping the estimate from the robot's feature points",
            iou,
            gates.min_mask_agreement_iou,
        )
    return before


def _visibility_if_few_points(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    anchored: Sim3 | None,
    robot_result: RobotAlignResult,
    start: AlignmentStart,
    check: CrossCheck,
    gates: QualityGates,
) -> RobotVisibility | None:
    """Where the robot falls in the frames (robot_visibility) under the best estimate there
    is (anchored, the robot method's, or where it started), measured only when too few
    points were found on it: the robot-points gate then says out of view or too few
    features. None without an estimate or with enough points."""
    seen = check.robot_points_seen if anchored is not None else robot_result.robot_points
    if seen is not None and seen >= gates.min_robot_points:
        return None
    estimate = anchored or robot_result.robot_base_from_sfm or start.estimate
    if estimate is None:
        return None
    return robot_visibility(observations, surface, estimate)


def _write_report(result: AlignmentResult, out_dir: str | Path | None) -> AlignmentResult:
    """out_dir/alignment.json (when out_dir is given); returns the result."""
    if out_dir is not None:
        path = Path(out_dir)
        path.mkdir(parents=True, exist_ok=True)
        (path / "alignment.json").write_text(
            json.dumps(result.to_dict(), indent=2) + "\n", encoding="utf-8"
        )
    return result


def _sfm_failed(sfm_result, gates: QualityGates) -> AlignmentResult:
    """Nothing to align: the SfM gates say why."""
    checked = tuple(check_reconstruction_gates(gates, sfm=sfm_result.report))
    failed = "; ".join(g.message for g in checked if not g.passed)
    return AlignmentResult(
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


def _deployment_still_list(
    manifest: WorkspaceManifest, stills: Mapping[str, str | Path | None] | Sequence[Any], robot
) -> list[DeploymentStill]:
    """`stills` as DeploymentStill objects (paths get their calibrated poses from the
    manifest); anything else is misuse (TypeError)."""
    if isinstance(stills, Mapping):
        return deployment_stills(manifest, stills.get("fixed"), stills.get("wrist"), robot=robot)
    still_list = [s for s in stills if isinstance(s, DeploymentStill)]
    if len(still_list) != len(stills):
        raise TypeError("stills must be a mapping of paths or DeploymentStill objects")
    return still_list


def choose_start(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    manifest: WorkspaceManifest,
    anchor: AnchorResult | None,
    still_list: Sequence[DeploymentStill],
    masks: MaskSource | None,
    robot_params: RobotAlignParams | None,
    timings: dict[str, float],
) -> AlignmentStart:
    """Where the robot-appearance method starts: the anchored estimate when anchoring
    succeeded; when only one still registered (and no backend masks), that still's pose with
    the scale found by initial_from_one_still; with no stills and no masks, the pose search
    over the support plane (or the cameras' level); else nothing (FPFH + RANSAC with backend
    masks, or infeasible).
    Records each search's seconds in `timings`."""
    initial = anchor.robot_base_from_sfm if anchor is not None and anchor.success else None
    if initial is not None:
        return AlignmentStart(initial, "given")
    registered = [r for r in anchor.stills if r.success] if anchor is not None else []
    if masks is None and len(registered) == 1:
        # One still (no wrist camera, or its still failed): it fixes all but the scale.
        t0 = time.perf_counter()
        still = registered[0]
        start, one_still = initial_from_one_still(
            still.sfm_from_camera, still.robot_base_from_camera, observations, surface, robot_params
        )
        one_still["still"] = still.name
        timings["one_still_s"] = time.perf_counter() - t0
        return AlignmentStart(start, "one_still", one_still, still)
    if masks is None and not still_list:
        # No stills and no segmentation backend: find the robot standing on the support by
        # analysis-by-synthesis. (Stills that were uploaded but do not anchor mean the
        # manifest's camera calibration is in doubt, and the dataset is rendered from it:
        # that fails rather than falling back.)
        t0 = time.perf_counter()
        start, searched = search_robot_pose(
            observations, surface, support_height(manifest), robot_params=robot_params
        )
        timings["pose_search_s"] = time.perf_counter() - t0
        return AlignmentStart(start, "pose_search", searched)
    return AlignmentStart(None, "given")


def _robot_estimate(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    start: AlignmentStart,
    masks: MaskSource | None,
    robot_params: RobotAlignParams | None,
) -> RobotAlignResult:
    """The robot-appearance method from `start`; a searched start is recorded as its first
    round, a pose search that found nothing as its reason. From one still, only the scale
    about the still's centre is fitted (its rotation and position come from the still)."""
    if start.source == "one_still" and start.estimate is not None and start.still is not None:
        still = start.still
        robot_result = fit_scale_about_still(
            still.sfm_from_camera,
            still.robot_base_from_camera,
            start.estimate.scale,
            observations,
            surface,
            robot_params,
        )
    else:
        robot_result = align_by_robot_appearance(
            observations, surface, initial=start.estimate, masks=masks, params=robot_params
        )
    if start.estimate is not None and start.source in ("one_still", "pose_search"):
        return dataclasses.replace(
            robot_result,
            initial_source=start.source,
            rounds=({start.source: start.info}, *robot_result.rounds),
        )
    if start.estimate is None and start.source == "pose_search":
        why = f"the pose search (no stills) found no robot pose: {start.info['reason']}"
        return dataclasses.replace(robot_result, reason=why)
    return robot_result


def cross_check(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    anchored: Sim3 | None,
    robot_result: RobotAlignResult,
    robot_params: RobotAlignParams | None,
) -> CrossCheck:
    """With an anchored estimate: how many reconstructed points lie on the posed robot under
    it, and how far the robot-appearance estimate (when it succeeded) is from it."""
    if anchored is None:
        return CrossCheck(None, None)
    # Is the robot in the capture at all? Points on the posed robot under the anchored
    # estimate (1-2 mm accurate): hundreds when it was filmed, a few table points
    # touching its base when it was not (the robot method's mask votes would count the
    # table seen where the robot should stand).
    _, distances = surface.closest_points(anchored.apply(observations.xyz))
    seen = int((distances <= (robot_params or RobotAlignParams()).inlier_threshold_m).sum())
    disagreement = None
    if robot_result.success:
        disagreement = sim3_error(robot_result.robot_base_from_sfm, anchored)
    return CrossCheck(seen, disagreement)


def alignment_status(
    final: Sim3 | None,
    method: AlignmentMethod | None,
    checked: Sequence[GateResult],
    robot_result: RobotAlignResult,
    start: AlignmentStart,
    check: CrossCheck,
    anchor: AnchorResult | None = None,
) -> tuple[AlignmentStatus, str]:
    """(status, reason): no estimate, a failed gate (their messages), or ok with how the
    estimate was found and how well the two methods agree."""
    failed = [g for g in checked if not g.passed]
    if final is None or failed:
        # Uploaded stills that did not register say why in their own words (issue 16 item 4),
        # whichever gate refused the estimate that stood in for them.
        reason = "; ".join(g.message for g in failed)
        stills = [s.reason for s in anchor.stills if not s.success] if anchor is not None else []
        missing = [r for r in stills if r not in reason]
        if missing:
            reason += " (" + "; ".join(missing) + ")"
        return ("no_estimate" if final is None else "gate_failed"), reason
    reason = f"aligned by {method.replace('_', ' ')}"
    if robot_result.initial_source == "one_still" and method == "robot_appearance":
        reason += f": the {start.info['still']} still fixed the pose, the robot the scale"
        if anchor is not None:
            reason += "".join(f" ({s.reason})" for s in anchor.stills if not s.success)
    if robot_result.initial_source == "pose_search":
        over = (
            "the level the cameras were held to (no level support plane reconstructed)"
            if start.info.get("support") == "cameras"
            else "the support plane"
        )
        reason += f", found with no stills by the pose search over {over}"
        if robot_result.mask_agreement_iou is not None:
            reason += ", refined on GrabCut masks of the frames"
    disagreement = check.disagreement
    if disagreement is not None:
        reason += (
            f"; methods agree within {disagreement.translation_mm:.1f} mm, "
            f"{disagreement.rotation_deg:.2f} deg, {disagreement.scale_error_percent:.2f} %"
        )
        if any("widened" in g.message for g in checked):
            reason += " (a weak cross-check: the robot-appearance estimate is uncertain)"
    return "ok", reason


def write_aligned_model(
    model_path: str | Path, robot_base_from_sfm: Sim3, out_path: str | Path
) -> Path:
    """Copy the COLMAP model at model_path into out_path with every camera and point mapped
    into the robot base frame (meters): what splat training and rendering consume."""
    pycolmap = require_pycolmap()
    model = pycolmap.Reconstruction(str(model_path))
    matrix = robot_base_from_sfm.matrix()[:3, :]
    model.transform(pycolmap.Sim3d(matrix))
    out = Path(out_path)
    out.mkdir(parents=True, exist_ok=True)
    model.write(str(out))
    return out
