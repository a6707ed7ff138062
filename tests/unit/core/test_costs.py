"""Unit tests of cost bookkeeping (services/core/costs.py): human time known at submission and
the per-job summary."""

from __future__ import annotations

import pytest

from services.core.costs import (
    CostItem,
    human_costs_at_submission,
    machine_costs,
    summarise_costs,
)
from services.core.manifest import parse_manifest
from tests.factories.manifest import make_manifest


def make_manifest_with_time(**human_time):
    data = make_manifest()
    data["human_time"] = human_time
    return parse_manifest(data)


def test_capture_defaults_to_the_measured_video_length():
    items = human_costs_at_submission(
        make_manifest_with_time(calibration_s=120, task_specification_s=30), 12.34567)
    assert items == [
        CostItem("human", "capture", 12.346, "measured"),
        CostItem("human", "calibration", 120.0, "declared"),
        CostItem("human", "task_specification", 30.0, "declared"),
    ]


def test_declared_capture_wins_over_the_video_length():
    items = human_costs_at_submission(make_manifest_with_time(capture_s=90), 12.0)
    assert items == [CostItem("human", "capture", 90.0, "declared")]


def test_zero_declared_capture_is_still_declared():
    [capture] = human_costs_at_submission(make_manifest_with_time(capture_s=0), 12.0)
    assert (capture.seconds, capture.source) == (0.0, "declared")


def test_machine_costs_round_and_carry_worker_kind():
    assert machine_costs(1.234567, 0.5, "gpu") == [
        CostItem("machine", "wall", 1.2346, "measured", "gpu"),
        CostItem("machine", "cpu", 0.5, "measured", "gpu"),
    ]


def test_negative_seconds_are_rejected():
    with pytest.raises(ValueError, match="non-negative"):
        CostItem("machine", "wall", -0.1, "measured")


def test_summary_totals_per_kind_and_category():
    entries = [
        *human_costs_at_submission(
            make_manifest_with_time(calibration_s=120, task_specification_s=30), 10.0),
        *machine_costs(2.0, 1.5, "cpu"),
        *machine_costs(3.25, 3.0, "gpu"),
        CostItem("human", "calibration", 60.0, "measured"),
    ]
    assert summarise_costs(entries) == {
        "human_seconds": 220.0,
        "human_by_category": {"capture": 10.0, "calibration": 180.0,
                              "task_specification": 30.0},
        "machine_wall_seconds": 5.25,
        "machine_cpu_seconds": 4.5,
    }


def test_summary_of_nothing_is_zero():
    assert summarise_costs([]) == {"human_seconds": 0.0, "human_by_category": {},
                                   "machine_wall_seconds": 0.0, "machine_cpu_seconds": 0.0}
