"""The disagreement gates judge the cross-check by each estimate's uncertainty (issue 16 item 8):
a good anchored estimate is not refused because a plain arm's weak robot-appearance estimate
disagrees with it, and a still registered into the wrong place still is. Synthetic estimates
with the spreads measured by bench/fidelity.py (seed 0, classic, 48 of 120 frames)."""

from __future__ import annotations

import dataclasses

import pytest

from services.core.geometry import Sim3Error
from services.reconstruction.align.gates import (
    QualityGates,
    check_reconstruction_gates,
    cross_check_uncertainty,
    failed_gates,
)
from tests.unit.reconstruction.align.test_gates import by_name, make_anchor, make_robot

# Measured: the plain Panda's robot-appearance estimate beside both stills (244 points).
PLAIN_PANDA_SPREAD = {"translation_mm": 10.8, "rotation_deg": 1.32, "scale_percent": 0.39}
PLAIN_PANDA_DISAGREEMENT = Sim3Error(translation_m=0.0154, rotation_deg=1.54, scale_error=0.0174)
# Measured: the same with a phone's look (drift_noise_bitrate, 305 points): 2.7x its spread.
PLAIN_PANDA_PHONE_SPREAD = {"translation_mm": 5.77, "rotation_deg": 1.09, "scale_percent": 0.50}
PLAIN_PANDA_PHONE_DISAGREEMENT = Sim3Error(
    translation_m=0.0157, rotation_deg=1.53, scale_error=0.0037
)
# Measured: the textured xArm7's (903 points) and its disagreement with anchoring.
TEXTURED_SPREAD = {"translation_mm": 1.24, "rotation_deg": 0.12, "scale_percent": 0.13}
TEXTURED_DISAGREEMENT = Sim3Error(translation_m=0.0011, rotation_deg=0.11, scale_error=0.0012)
# PosedRobotSurface.reach_m at the capture joints (the bench's block_into_bowl captures).
PANDA_REACH_M = 0.838
XARM7_REACH_M = 0.748


def gates_for(spread, disagreement, reach_m, robot_points):
    return check_reconstruction_gates(
        QualityGates(),
        anchor=make_anchor(),
        robot=dataclasses.replace(make_robot(spread=spread), robot_points=robot_points),
        disagreement=disagreement,
        robot_reach_m=reach_m,
    )


def test_the_scale_is_no_more_certain_than_the_translation_spread_over_the_reach():
    uncertainty = cross_check_uncertainty(PLAIN_PANDA_SPREAD, PANDA_REACH_M)
    # 10.8 mm over 0.84 m: 1.29 %, where the bootstrap claimed 0.39 % (actual error 1.69 %).
    assert uncertainty["scale_percent"] == pytest.approx(10.8 / 8.38)
    assert uncertainty["translation_mm"] == 10.8 and uncertainty["rotation_deg"] == 1.32
    # A textured arm: the lever bound (0.17 %) sits near its bootstrap (0.13 %).
    textured = cross_check_uncertainty(TEXTURED_SPREAD, XARM7_REACH_M)
    assert textured["scale_percent"] == pytest.approx(max(0.13, 1.24 / 7.48))
    # Without a reach or a spread: the bootstrap as it is, or nothing.
    assert cross_check_uncertainty(PLAIN_PANDA_SPREAD, None) == PLAIN_PANDA_SPREAD
    assert cross_check_uncertainty(None, PANDA_REACH_M) == {}


def test_a_good_anchor_is_not_refused_because_a_weak_cross_check_disagrees():
    # The false refusal of the sweep: anchored 2.3 mm from the truth, the plain arm's
    # cross-check 1.74 % apart in scale against a 1.5 % floor its 0.39 % bootstrap kept.
    before = by_name(gates_for(PLAIN_PANDA_SPREAD, PLAIN_PANDA_DISAGREEMENT, None, 900))
    assert not before["disagreement_scale_percent"].passed
    gates = gates_for(PLAIN_PANDA_SPREAD, PLAIN_PANDA_DISAGREEMENT, PANDA_REACH_M, 244)
    assert failed_gates(gates) == []
    scale = by_name(gates)["disagreement_scale_percent"]
    assert scale.threshold == pytest.approx(3 * 10.8 / 8.38)
    assert "translation spread over the robot's 0.84 m reach" in scale.message
    assert "bootstrap 0.39 %" in scale.message and "a weak cross-check" in scale.message


def test_a_few_point_cross_check_is_no_more_certain_than_its_class():
    # The phone-look plain Panda: 15.7 mm apart, 2.7x its 5.8 mm bootstrap spread; a plain
    # arm's floor (10 mm / 1.0 deg / 1.0 % with under 600 points) gives the margin back.
    gates = by_name(
        gates_for(PLAIN_PANDA_PHONE_SPREAD, PLAIN_PANDA_PHONE_DISAGREEMENT, PANDA_REACH_M, 305)
    )
    assert all(g.passed for g in gates.values())
    translation = gates["disagreement_mm"]
    assert translation.threshold == pytest.approx(30.0)
    assert "least uncertainty with 305 robot points (fewer than 600" in translation.message
    assert gates["disagreement_deg"].threshold == pytest.approx(3.27)
    assert gates["disagreement_scale_percent"].threshold == pytest.approx(3.0)
    # The same spread on a textured arm's 900 points: only the spread widens (17.3 mm).
    many = by_name(
        gates_for(PLAIN_PANDA_PHONE_SPREAD, PLAIN_PANDA_PHONE_DISAGREEMENT, PANDA_REACH_M, 900)
    )
    assert many["disagreement_mm"].threshold == pytest.approx(3 * 5.77)


def test_a_still_registered_into_the_wrong_place_is_still_refused():
    # One still matched to the wrong place puts the anchored estimate decimetres or degrees
    # off: the weak cross-check's widened thresholds (32 mm, 4.0 deg, 3.9 %) still catch it.
    for wrong in (
        Sim3Error(translation_m=0.15, rotation_deg=1.0, scale_error=0.01),
        Sim3Error(translation_m=0.01, rotation_deg=6.0, scale_error=0.01),
        Sim3Error(translation_m=0.01, rotation_deg=1.0, scale_error=0.06),
    ):
        plain = gates_for(PLAIN_PANDA_SPREAD, wrong, PANDA_REACH_M, 244)
        failed = {g.name for g in failed_gates(plain)}
        assert failed and failed <= {
            "disagreement_mm",
            "disagreement_deg",
            "disagreement_scale_percent",
        }, failed
    # Beside a textured arm's certain estimate the floors hold: 3 cm apart is refused.
    wrong = Sim3Error(translation_m=0.03, rotation_deg=0.2, scale_error=0.002)
    gates = by_name(gates_for(TEXTURED_SPREAD, wrong, XARM7_REACH_M, 903))
    assert not gates["disagreement_mm"].passed and gates["disagreement_mm"].threshold == 10.0
    assert "one of them is wrong" in gates["disagreement_mm"].message


def test_a_textured_cross_check_keeps_the_floors():
    gates = by_name(gates_for(TEXTURED_SPREAD, TEXTURED_DISAGREEMENT, XARM7_REACH_M, 903))
    assert all(g.passed for g in gates.values())
    assert gates["disagreement_mm"].threshold == 10.0
    assert gates["disagreement_deg"].threshold == 1.5
    assert gates["disagreement_scale_percent"].threshold == 1.5
    assert "widened" not in gates["disagreement_scale_percent"].message
