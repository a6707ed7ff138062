"""bench/fidelity.py's acceptance_violations: issue 16's acceptance judged per swept case (the
slow sweep test asserts it), on hand-made case records."""

from __future__ import annotations

import copy

from bench.fidelity import acceptance_violations, markdown


def error(mm: float, deg: float, percent: float) -> dict:
    return {"translation_mm": mm, "rotation_deg": deg, "scale_error_percent": percent}


def case(textured: bool, **outcomes: str) -> dict:
    good = error(1.0, 0.1, 0.1)
    return {
        "robot": "xarm7",
        "textured": textured,
        "variant": "classic",
        "seed": 0,
        "result": {
            "sfm": {"success": True, "reason": ""},
            "alignment": {
                "status": "ok",
                "reason": "aligned by anchoring",
                "final": good,
                "robot_appearance": good,
                "robot_appearance_no_stills": good,
                "no_stills_status": "ok",
                "no_stills_reason": "aligned by robot appearance",
                "no_stills_failed_gates": [],
            },
            "outcomes": {"final": "within", "robot_appearance": "within", "no_stills": "within"}
            | outcomes,
        },
    }


def test_cases_inside_their_bounds_meet_the_acceptance():
    assert acceptance_violations(case(True)) == []
    assert acceptance_violations(case(False)) == []
    # A plain arm's cross-check beside the stills is not bounded by the issue.
    assert acceptance_violations(case(False, robot_appearance="outside")) == []


def test_a_textured_robot_estimate_outside_or_refused_violates_it():
    assert (
        "textured robot_appearance outside"
        in acceptance_violations(case(True, robot_appearance="outside"))[0]
    )
    assert "textured no_stills refused" in acceptance_violations(case(True, no_stills="refused"))[0]


def test_an_anchored_estimate_refused_or_outside_violates_it():
    found = acceptance_violations(case(False, final="refused"))
    assert len(found) == 1 and found[0].startswith("anchored estimate refused")


def test_a_plain_no_stills_job_is_within_or_refused_with_its_real_reason():
    assert acceptance_violations(case(False, no_stills="outside"))[0].startswith(
        "plain no-stills job succeeded outside"
    )
    refused = case(False, no_stills="refused")
    refused["result"]["alignment"] |= {
        "no_stills_status": "gate_failed",
        "no_stills_reason": "robot-appearance spread 7.7 mm > 5.0 mm: ... upload both stills",
        "no_stills_failed_gates": ["robot_spread_mm"],
    }
    assert acceptance_violations(refused) == []
    not_in_view = copy.deepcopy(refused)
    not_in_view["result"]["alignment"]["no_stills_reason"] = "the robot is not in view"
    assert "without the real reason" in acceptance_violations(not_in_view)[0]
    no_gate = copy.deepcopy(refused)
    no_gate["result"]["alignment"]["no_stills_failed_gates"] = []
    assert "without a failed gate" in acceptance_violations(no_gate)[0]


def test_a_failed_sfm_violates_it():
    failed = case(True)
    failed["result"]["sfm"] = {"success": False, "reason": "registered 3 of 48"}
    assert acceptance_violations(failed) == ["sfm failed: registered 3 of 48"]


def test_the_readme_table_shows_how_far_sfm_itself_stands_from_the_truth():
    bent = case(True)
    bent["result"]["sfm"] |= {"registered": 48, "frames": 48, "misregistered": 0}
    bent["result"]["truth_fit"] = {"inlier_cameras": {"median_mm": 3.542, "median_deg": 0.2014}}
    unfitted = copy.deepcopy(bent)
    del unfitted["result"]["truth_fit"]
    rows = markdown([bent, unfitted]).splitlines()
    assert "SfM vs truth" in rows[0]
    assert "| 48/48 / 0 | 3.5 / 0.20 | 1.0 / 0.10 / 0.10 (within) |" in rows[2]
    assert "| 48/48 / 0 | - | 1.0 / 0.10 / 0.10 (within) |" in rows[3]
