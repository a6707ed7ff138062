"""Unit tests of services/reconstruction/align/gates.py: thresholds validate, each gate compares in
the right direction, messages carry the measured value and the threshold, and the cross-check
gates know when they could not be measured."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.core.geometry import Sim3, Sim3Error
from services.reconstruction.align.anchor import AnchorResult, StillRegistration
from services.reconstruction.align.appearance import RobotAlignResult
from services.reconstruction.align.gates import (
    GateResult,
    QualityGates,
    check_decomposition_gates,
    check_reconstruction_gates,
    check_splat_gates,
    failed_gates,
    robot_estimate_passes,
)
from services.reconstruction.align.observations import RobotVisibility
from services.reconstruction.sfm import SfmReport


def make_report(registered: int = 40, frames: int = 40, reprojection: float | None = 0.5):
    return SfmReport(
        frames=frames,
        registered=registered,
        registered_fraction=registered / frames,
        models=1,
        points=5000,
        observations=20000,
        mean_reprojection_error_px=reprojection,
        mean_track_length=4.0,
        camera=None,
        timings_s={},
        params={},
    )


def make_anchor(success: bool = True, *, rms: float = 1.2, inliers=(200, 50), matches=(220, 80)):
    stills = tuple(
        StillRegistration(
            name=name,
            success=success,
            status="ok" if success else "too_few_matches",
            reason=f"{name} still " + ("registered" if success else "had 3 matches"),
            matches=m,
            inliers=i,
        )
        for name, i, m in zip(("fixed", "wrist"), inliers, matches, strict=True)
    )
    if not success:
        return AnchorResult(False, "too_few_stills", "anchoring needs two stills", stills)
    return AnchorResult(
        True, "ok", "anchored", stills, Sim3.identity(), Sim3.identity(), reprojection_rms_px=rms
    )


def make_robot(
    success: bool = True,
    *,
    residual_m: float = 0.002,
    inlier_ratio: float = 0.9,
    spread: dict | None = None,
):
    if not success:
        return RobotAlignResult(False, "too_few_robot_points", "only 3 points on the robot")
    return RobotAlignResult(
        True,
        "ok",
        "aligned",
        robot_base_from_sfm=Sim3.identity(),
        residual_rms_m=residual_m,
        inlier_ratio=inlier_ratio,
        robot_points=400,
        spread=spread,
    )


def by_name(results: list[GateResult]) -> dict[str, GateResult]:
    return {g.name: g for g in results}


def test_thresholds_are_validated():
    QualityGates()
    with pytest.raises(ValueError, match="min_registered_fraction"):
        QualityGates(min_registered_fraction=1.5)
    with pytest.raises(ValueError, match="max_disagreement_mm"):
        QualityGates(max_disagreement_mm=0.0)


def test_low_registered_fraction_fails_with_value_and_threshold():
    gates = check_reconstruction_gates(QualityGates(), sfm=make_report(registered=21, frames=50))
    gate = by_name(gates)["registered_fraction"]
    assert not gate.passed
    assert gate.value == pytest.approx(0.42)
    assert gate.threshold == 0.8
    assert gate.message.startswith("registered fraction 0.42 < 0.80")
    assert "21 of 50 frames" in gate.message
    assert by_name(gates)["reprojection_error_px"].passed


def test_a_handful_of_registered_frames_fails_even_when_all_registered():
    gates = check_reconstruction_gates(QualityGates(), sfm=make_report(registered=4, frames=4))
    gate = by_name(gates)["registered_frames"]
    assert not gate.passed and gate.value == 4 and gate.threshold == 12
    assert gate.message.startswith("registered frames 4 < 12") and "too short" in gate.message
    assert by_name(gates)["registered_fraction"].passed


def test_a_good_reconstruction_passes_every_gate():
    disagreement = Sim3Error(translation_m=0.002, rotation_deg=0.2, scale_error=0.001)
    gates = check_reconstruction_gates(
        QualityGates(),
        sfm=make_report(),
        anchor=make_anchor(),
        robot=make_robot(),
        disagreement=disagreement,
    )
    assert failed_gates(gates) == []
    names = [g.name for g in gates]
    assert names == [
        "registered_frames",
        "registered_fraction",
        "reprojection_error_px",
        "alignment_estimate",
        "robot_points",
        "anchor_inlier_ratio",
        "anchor_reprojection_px",
        "alignment_residual_mm",
        "alignment_inlier_ratio",
        "disagreement_mm",
        "disagreement_deg",
        "disagreement_scale_percent",
    ]
    assert by_name(gates)["disagreement_mm"].message == "alignment disagreement 2.0 mm <= 10.0 mm"
    assert by_name(gates)["anchor_inlier_ratio"].value == pytest.approx(250 / 300)


@pytest.mark.parametrize(
    ("field", "value", "gate"),
    [
        ("translation_m", 0.05, "disagreement_mm"),
        ("rotation_deg", 5.0, "disagreement_deg"),
        ("scale_error", 0.05, "disagreement_scale_percent"),
    ],
)
def test_disagreeing_estimates_fail_the_cross_check(field, value, gate):
    disagreement = dataclasses.replace(
        Sim3Error(translation_m=0.001, rotation_deg=0.1, scale_error=0.001), **{field: value}
    )
    gates = check_reconstruction_gates(
        QualityGates(), anchor=make_anchor(), robot=make_robot(), disagreement=disagreement
    )
    assert [g.name for g in failed_gates(gates)] == [gate]
    assert "disagree" in by_name(gates)[gate].message


def test_an_uncertain_robot_estimate_widens_the_cross_check_and_says_so():
    # A plain white arm: the robot estimate's bootstrap spread is 8 mm / 1.2 deg / 0.9 %.
    spread = {"translation_mm": 8.0, "rotation_deg": 1.2, "scale_percent": 0.9}
    # Built on as many points as a textured arm's: only the spread widens the check (a plain
    # arm's few points add their class's floor, see test_cross_check_gates.py).
    robot = dataclasses.replace(make_robot(spread=spread), robot_points=900)
    near = Sim3Error(translation_m=0.02, rotation_deg=3.0, scale_error=0.02)
    gates = by_name(
        check_reconstruction_gates(
            QualityGates(), anchor=make_anchor(), robot=robot, disagreement=near
        )
    )
    assert gates["disagreement_mm"].passed
    assert gates["disagreement_mm"].threshold == pytest.approx(24.0)
    assert "widened from 10.0 mm" in gates["disagreement_mm"].message
    assert gates["disagreement_deg"].threshold == pytest.approx(3.6)
    assert gates["disagreement_scale_percent"].threshold == pytest.approx(2.7)
    far = Sim3Error(translation_m=0.03, rotation_deg=0.1, scale_error=0.001)
    gates = by_name(
        check_reconstruction_gates(
            QualityGates(), anchor=make_anchor(), robot=robot, disagreement=far
        )
    )
    assert not gates["disagreement_mm"].passed
    assert gates["disagreement_mm"].message.startswith("alignment disagreement 30.0 mm > 24.0 mm")
    # A tight spread keeps the floor.
    tight = make_robot(spread={"translation_mm": 1.0, "rotation_deg": 0.1, "scale_percent": 0.1})
    tight = dataclasses.replace(tight, robot_points=900)
    gates = by_name(
        check_reconstruction_gates(
            QualityGates(), anchor=make_anchor(), robot=tight, disagreement=far
        )
    )
    assert gates["disagreement_mm"].threshold == 10.0


def test_a_robot_estimate_used_alone_must_be_certain_enough():
    shaky = make_robot(spread={"translation_mm": 9.0, "rotation_deg": 1.2, "scale_percent": 0.8})
    gates = check_reconstruction_gates(
        QualityGates(), anchor=make_anchor(success=False), robot=shaky, robot_is_final=True
    )
    failed = {g.name: g for g in failed_gates(gates)}
    assert set(failed) == {"robot_spread_mm", "robot_spread_deg", "robot_spread_percent"}
    assert failed["robot_spread_mm"].message.startswith("robot-appearance spread 9.0 mm > 3.0 mm")
    # Uploaded stills that did not register are named with their own reasons (issue 16
    # item 4), not a generic "upload both stills".
    message = failed["robot_spread_mm"].message
    assert "fixed still had 3 matches" in message and "wrist still had 3 matches" in message
    assert "upload both" not in message
    no_stills = check_reconstruction_gates(QualityGates(), robot=shaky, robot_is_final=True)
    assert "upload both deployment-camera stills" in by_name(no_stills)["robot_spread_mm"].message
    # As a cross-check next to anchoring, the same spread only widens the disagreement gates.
    gates = check_reconstruction_gates(
        QualityGates(), anchor=make_anchor(), robot=shaky, disagreement=Sim3Error(0.001, 0.1, 0.0)
    )
    assert failed_gates(gates) == []


def test_a_robot_estimate_used_alone_is_judged_by_the_bound_a_textured_arm_must_meet():
    # bench/fidelity.py run 3: textured no-stills estimates within 3 mm / 0.3 deg / 0.3 % had
    # spreads up to 1.6 mm / 0.28 deg; xarm7 brick_tiles (4.6 mm off) had 2.9 mm / 0.31 deg.
    within = make_robot(spread={"translation_mm": 1.2, "rotation_deg": 0.12, "scale_percent": 0.13})
    within = dataclasses.replace(within, robot_points=900)
    gates = check_reconstruction_gates(
        QualityGates(), robot=within, robot_is_final=True, robot_reach_m=0.75
    )
    assert failed_gates(gates) == []
    assert by_name(gates)["robot_spread_percent"].value == pytest.approx(0.16)  # 1.2 mm / 0.75 m
    brick = make_robot(spread={"translation_mm": 2.9, "rotation_deg": 0.31, "scale_percent": 0.25})
    brick = dataclasses.replace(brick, robot_points=991)
    failed = {g.name for g in failed_gates(
        check_reconstruction_gates(QualityGates(), robot=brick, robot_is_final=True,
                                   robot_reach_m=0.75)
    )}  # fmt: skip
    assert failed == {"robot_spread_deg", "robot_spread_percent"}  # 2.9 / 0.75 = 0.39 %
    # The scale alone: a tight bootstrap, but a translation spread that the reach turns into
    # 0.34 % of scale (panda rolling_shutter-like).
    lever = make_robot(spread={"translation_mm": 2.9, "rotation_deg": 0.1, "scale_percent": 0.05})
    lever = dataclasses.replace(lever, robot_points=900)
    by = by_name(check_reconstruction_gates(
        QualityGates(), robot=lever, robot_is_final=True, robot_reach_m=0.84
    ))  # fmt: skip
    assert by["robot_spread_mm"].passed and not by["robot_spread_percent"].passed
    assert by["robot_spread_percent"].message.startswith("robot-appearance spread in scale 0.35 %")


def test_a_capture_that_missed_the_robot_fails_even_when_the_stills_anchor_it():
    # Where the anchored robot projects (46 of 48 frames), the frames show the table behind it.
    missed_video = RobotVisibility(frames=48, frames_in_view=46, inside=900, seen_through=850)
    gates = check_reconstruction_gates(
        QualityGates(),
        anchor=make_anchor(),
        robot=make_robot(success=False),
        robot_visibility=missed_video,
    )
    assert by_name(gates)["alignment_estimate"].passed
    (missed,) = failed_gates(gates)
    assert missed.name == "robot_points" and missed.value == 0 and missed.threshold == 30
    assert missed.message.startswith("reconstructed points on the robot 0 < 30")
    assert "the robot is not in view" in missed.message
    assert "850 of the 900 features there lie behind it" in missed.message


def test_robot_points_gate_says_out_of_view_only_when_the_projected_robot_is_not_there():
    # Issue 16 item 5: "not in view" only when it is not; else "in view, too few features".
    robot = make_robot(success=False)
    cases = {
        "outside": RobotVisibility(frames=48, frames_in_view=3, inside=10, seen_through=2),
        "plain": RobotVisibility(frames=48, frames_in_view=48, inside=40, seen_through=3),
    }
    messages = {
        name: by_name(
            check_reconstruction_gates(QualityGates(), robot=robot, robot_visibility=visibility)
        )["robot_points"].message
        for name, visibility in cases.items()
    }
    # Without stills the placement itself may be wrong: both causes, with the numbers.
    assert "the robot was not located" in messages["outside"]
    assert "projects into 3 of 48 frames and 2 of the 10 features" in messages["outside"]
    assert "upload the deployment-camera stills" in messages["outside"]
    assert "not in view" not in messages["outside"]
    # Anchored, the placement is known: out of the frames is out of view.
    anchored_outside = by_name(
        check_reconstruction_gates(
            QualityGates(),
            anchor=make_anchor(),
            robot=robot,
            robot_points_seen=4,
            robot_visibility=cases["outside"],
        )
    )["robot_points"].message
    assert (
        "the robot is not in view (the robot model projects into 3 of 48 frames)"
        in anchored_outside
    )
    assert "the robot is in view but gives too few features to locate it" in messages["plain"]
    assert "projects into 48 of 48 frames; 3 of the 40 features" in messages["plain"]
    assert "upload the deployment-camera stills" in messages["plain"]
    assert "not in view" not in messages["plain"]
    # Anchored already: the advice is to film the robot better, not to upload stills.
    anchored = check_reconstruction_gates(
        QualityGates(),
        anchor=make_anchor(),
        robot=robot,
        robot_points_seen=12,
        robot_visibility=cases["plain"],
    )
    assert "film it closer" in by_name(anchored)["robot_points"].message
    # With no estimate to project, neither cause is claimed alone.
    unknown = by_name(check_reconstruction_gates(QualityGates(), robot=robot))["robot_points"]
    assert "out of view, or in view but gives too few features" in unknown.message


def test_an_estimate_refined_on_image_masks_is_gated_on_their_agreement():
    refined = dataclasses.replace(
        make_robot(spread={"translation_mm": 0.5, "rotation_deg": 0.05, "scale_percent": 0.05}),
        mask_agreement_iou=0.6,
    )
    gates = check_reconstruction_gates(QualityGates(), robot=refined, robot_is_final=True)
    (failed,) = failed_gates(gates)
    assert failed.name == "mask_agreement_iou" and failed.value == 0.6
    assert failed.message.startswith("image-mask agreement (IoU) 0.60 < 0.85")
    agreeing = dataclasses.replace(refined, mask_agreement_iou=0.95)
    gates = check_reconstruction_gates(QualityGates(), robot=agreeing, robot_is_final=True)
    assert failed_gates(gates) == [] and by_name(gates)["mask_agreement_iou"].passed


def test_the_cross_check_is_not_measured_with_one_estimate_and_fails_only_when_required():
    unchecked = QualityGates(min_robot_points=0)
    gates = check_reconstruction_gates(unchecked, anchor=make_anchor(), robot=make_robot(False))
    cross = by_name(gates)["disagreement_mm"]
    assert cross.passed and cross.value is None
    assert "only one alignment estimate" in cross.message
    strict = check_reconstruction_gates(
        QualityGates(require_cross_check=True, min_robot_points=0),
        anchor=make_anchor(),
        robot=make_robot(False),
    )
    assert {g.name for g in failed_gates(strict)} == {
        "disagreement_mm",
        "disagreement_deg",
        "disagreement_scale_percent",
    }


def test_no_estimate_fails_with_both_methods_reasons():
    gates = check_reconstruction_gates(
        QualityGates(), anchor=make_anchor(success=False), robot=make_robot(success=False)
    )
    estimate = by_name(gates)["alignment_estimate"]
    assert not estimate.passed
    assert "0 of 2 alignment methods succeeded" in estimate.message
    assert "anchoring needs two stills" in estimate.message
    assert "only 3 points on the robot" in estimate.message


def test_stills_that_did_not_register_are_the_reason_not_a_missing_robot():
    # Both stills uploaded, neither registered (a brick wall): the robot method had no start
    # and counted no points; the refusal is the stills', not "upload the stills".
    never_ran = RobotAlignResult(
        False, "no_initial_estimate", "the robot-appearance method needs an initial estimate"
    )
    gates = check_reconstruction_gates(
        QualityGates(), anchor=make_anchor(success=False), robot=never_ran
    )
    failed = by_name(failed_gates(gates))
    assert set(failed) == {"alignment_estimate"}
    assert "anchoring needs two stills" in failed["alignment_estimate"].message
    # A robot method that ran and found few points still fails the robot-points gate.
    few = check_reconstruction_gates(
        QualityGates(), anchor=make_anchor(success=False), robot=make_robot(success=False)
    )
    assert "robot_points" in by_name(failed_gates(few))


def test_method_quality_gates_compare_in_the_right_direction():
    gates = check_reconstruction_gates(
        QualityGates(),
        anchor=make_anchor(rms=4.5, inliers=(30, 10), matches=(200, 100)),
        robot=make_robot(residual_m=0.009, inlier_ratio=0.3),
        disagreement=Sim3Error(0.001, 0.1, 0.001),
    )
    failed = {g.name: g for g in failed_gates(gates)}
    assert set(failed) == {
        "anchor_inlier_ratio",
        "anchor_reprojection_px",
        "alignment_residual_mm",
        "alignment_inlier_ratio",
    }
    assert failed["alignment_residual_mm"].message.startswith(
        "robot alignment residual 9.0 mm > 6.0 mm"
    )
    assert failed["anchor_inlier_ratio"].message.startswith(
        "deployment-still inlier ratio 0.13 < 0.30"
    )


def test_a_searched_estimate_that_does_not_fit_blames_the_search_before_the_joints():
    # bench/fidelity.py, plain Panda with shadows, no stills: the pose search settled 312 mm /
    # 157 deg off, its fit 15.9 mm / 0.32 inliers; the capture joints were right.
    searched = dataclasses.replace(
        make_robot(residual_m=0.0159, inlier_ratio=0.32), initial_source="pose_search"
    )
    failed = by_name(failed_gates(check_reconstruction_gates(QualityGates(), robot=searched)))
    assert set(failed) == {"alignment_residual_mm", "alignment_inlier_ratio"}
    for gate in failed.values():
        message = gate.message
        assert "the pose search found no pose that fits the robot's 400 reconstructed" in message
        assert message.index("upload both deployment-camera stills") < message.index(
            "check capture_joint_positions"
        )
    # From the anchored estimate the joints stay the first suspect.
    given = check_reconstruction_gates(
        QualityGates(), robot=make_robot(residual_m=0.0159, inlier_ratio=0.32)
    )
    message = by_name(given)["alignment_residual_mm"].message
    assert "pose search" not in message and "check capture_joint_positions" in message


def test_missing_reprojection_error_fails_its_gate():
    gates = check_reconstruction_gates(QualityGates(), sfm=make_report(0, 40, None))
    gate = by_name(gates)["reprojection_error_px"]
    assert not gate.passed and gate.value is None
    assert "no model" in gate.message


def test_both_estimates_without_their_disagreement_is_misuse():
    with pytest.raises(ValueError, match="disagreement"):
        check_reconstruction_gates(QualityGates(), anchor=make_anchor(), robot=make_robot())


def test_gate_results_are_json_ready():
    gates = check_reconstruction_gates(QualityGates(), sfm=make_report())
    data = [g.to_dict() for g in gates]
    assert data[0]["name"] == "registered_frames" and data[0]["kind"] == "min"
    assert np.isfinite(data[0]["value"])


def test_splat_gate_fails_below_the_psnr_floor_with_the_adapters_message():
    gates = QualityGates()
    (low,) = check_splat_gates(gates, 17.04)
    assert not low.passed
    assert low.message == (
        "splat held-out PSNR 17.0 dB < 18.0 dB: the capture does not explain unseen views; "
        "film more slowly with more overlap"
    )
    assert check_splat_gates(gates, 18.0)[0].passed
    assert check_splat_gates(gates, None)[0].passed  # no held-out views: not measured


def test_decomposition_gate_fails_when_background_stays_near_the_robot():
    gates = QualityGates()
    (near,) = check_decomposition_gates(gates, 0.023)
    assert not near.passed
    assert near.message == (
        "2.3% of the background lies within 1 cm of the robot (limit 1%): the alignment is off"
    )
    assert check_decomposition_gates(gates, 0.01)[0].passed
    with pytest.raises(ValueError, match="max_background_near_robot_fraction"):
        QualityGates(max_background_near_robot_fraction=1.5)


def test_without_stills_a_few_point_estimate_refined_on_masks_is_no_more_certain_than_its_floor():
    # A plain arm's pose-search estimate (400 robot points < 600) refined on GrabCut masks
    # with a reassuring spread: the measured bias of such estimates (bench/fidelity.py:
    # 7.7 mm / 0.91 deg off with every other gate passing) is not in the spread, so the class
    # floor decides: refused.
    tight = {"translation_mm": 1.5, "rotation_deg": 0.2, "scale_percent": 0.2}
    searched = dataclasses.replace(
        make_robot(spread=tight), initial_source="pose_search", mask_agreement_iou=0.95
    )
    gates = by_name(check_reconstruction_gates(QualityGates(), robot=searched, robot_is_final=True))
    assert not gates["robot_spread_mm"].passed and not gates["robot_spread_deg"].passed
    assert gates["robot_spread_mm"].message.startswith(
        "robot-appearance uncertainty (400 robot points, no registered still, refined on GrabCut "
        "masks) 10.0 mm > 3.0 mm"
    )
    assert "upload both deployment-camera stills" in gates["robot_spread_mm"].message
    fpfh = dataclasses.replace(searched, initial_source="fpfh")  # no search hit: FPFH's start
    gates = by_name(check_reconstruction_gates(QualityGates(), robot=fpfh, robot_is_final=True))
    assert not gates["robot_spread_mm"].passed
    # Its points standing alone (no masks: a textured arm's 32-frame capture gave 362 points,
    # 2.7 mm off), a textured arm's many points, or a registered still that fixed the pose:
    # judged by the spread.
    points_alone = dataclasses.replace(searched, mask_agreement_iou=None)
    many = dataclasses.replace(searched, robot_points=900)
    one_still = dataclasses.replace(searched, initial_source="one_still")
    for robot in (points_alone, many, one_still):
        gates = by_name(
            check_reconstruction_gates(QualityGates(), robot=robot, robot_is_final=True)
        )
        assert gates["robot_spread_mm"].passed and gates["robot_spread_deg"].passed
    assert robot_estimate_passes(QualityGates(), points_alone)  # refining on masks: not needed
