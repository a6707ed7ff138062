"""Unit tests of cost bookkeeping (services/core/costs.py): human time known at submission, the
per-job summary, the fixed/marginal split and the break-even against teleoperation."""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

import pytest

from services.core.costs import (
    BREAK_EVEN_FORMULA,
    FIXED_STAGES,
    MARGINAL_STAGES,
    CostItem,
    break_even,
    cost_part,
    elapsed_span_s,
    human_costs_at_submission,
    machine_costs,
    machine_seconds_by_stage,
    split_costs,
    summarise_costs,
)
from services.core.dag import PIPELINE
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


@dataclass(frozen=True)
class Entry:
    """A cost record as the store holds it: a CostItem plus the stage it was measured in."""

    kind: str
    category: str
    seconds: float
    stage: str = ""


def shard(stage: str, wall: float, cpu: float, gpu: float | None = None) -> list[Entry]:
    entries = [Entry("machine", "wall", wall, stage), Entry("machine", "cpu", cpu, stage)]
    return entries + ([Entry("machine", "gpu", gpu, stage)] if gpu is not None else [])


JOB = [
    Entry("human", "capture", 60.0),
    Entry("human", "calibration", 120.0),
    *shard("ingest", 2.0, 1.5),
    *shard("reconstruct", 300.0, 280.0, gpu=250.0),
    *shard("tamp", 100.0, 99.0),
    *shard("tamp", 50.0, 49.0),  # a second shard (or a retried attempt) adds up
    *shard("augment", 20.0, 19.0),
    *shard("render", 30.0, 10.0, gpu=25.0),
    *shard("publish", 2.0, 1.0),
    *shard("finetune", 500.0, 400.0),
]


def test_every_pipeline_stage_is_priced_in_exactly_one_part():
    assert set(FIXED_STAGES).isdisjoint(MARGINAL_STAGES)
    assert {s.stage for s in PIPELINE} == set(FIXED_STAGES) | set(MARGINAL_STAGES)
    assert cost_part("finetune") == "other"


def test_stage_totals_sum_shards_and_keep_pipeline_order():
    stages = machine_seconds_by_stage(JOB)
    assert [s.stage for s in stages] == [
        "ingest", "reconstruct", "tamp", "augment", "render", "publish", "finetune"]
    tamp = next(s for s in stages if s.stage == "tamp")
    assert (tamp.part, tamp.wall_s, tamp.cpu_s, tamp.gpu_s) == ("fixed", 150.0, 148.0, None)
    render = next(s for s in stages if s.stage == "render")
    assert (render.part, render.gpu_s) == ("marginal", 25.0)


def test_split_puts_human_time_in_the_fixed_part_and_divides_the_marginal_part():
    split = split_costs(JOB, accepted_demos=8)
    assert split.human_s == 180.0
    assert split.fixed_machine_wall_s == 2.0 + 300.0 + 150.0
    assert split.fixed_s == 180.0 + 452.0
    assert split.marginal_machine_wall_s == 52.0
    assert split.marginal_s_per_demo == 6.5
    assert split.marginal_cpu_s_per_demo == (19.0 + 10.0 + 1.0) / 8
    assert split.other_machine_wall_s == 500.0
    total_wall = sum(e.seconds for e in JOB if e.category == "wall")
    assert (split.fixed_machine_wall_s + split.marginal_s_per_demo * 8
            + split.other_machine_wall_s) == pytest.approx(total_wall)


def test_zero_accepted_demos_leave_the_marginal_cost_unknown():
    split = split_costs(JOB, accepted_demos=0)
    assert split.marginal_s_per_demo is None and split.marginal_machine_wall_s == 52.0
    result = break_even(fixed_s=split.fixed_s, marginal_s_per_demo=None, teleop_s_per_demo=30)
    assert result.demos is None and "no accepted demonstrations" in result.reason
    with pytest.raises(ValueError, match="non-negative"):
        split_costs(JOB, accepted_demos=-1)


def test_break_even_is_the_ceiling_of_fixed_over_the_saving_per_demo():
    # The paper's BlockIntoBowl: 36 minutes fixed, a few tenths of a second per demo, 73 demos.
    result = break_even(fixed_s=36 * 60, marginal_s_per_demo=0.4, teleop_s_per_demo=30)
    assert result.demos == math.ceil(2160 / 29.6) == 73
    assert result.formula == BREAK_EVEN_FORMULA and result.reason is None
    # At n* generating costs no more than teleoperating, one demo fewer it costs more.
    n = result.demos
    assert 2160 + n * 0.4 <= n * 30 and 2160 + (n - 1) * 0.4 > (n - 1) * 30


def test_an_exact_division_breaks_even_at_the_quotient():
    assert break_even(fixed_s=100.0, marginal_s_per_demo=5.0, teleop_s_per_demo=30).demos == 4


def test_generation_never_breaks_even_when_a_demo_costs_no_less_than_teleop():
    for marginal in (30.0, 45.5):
        result = break_even(fixed_s=10.0, marginal_s_per_demo=marginal, teleop_s_per_demo=30)
        assert result.demos is None and "never breaks even" in result.reason


@pytest.mark.parametrize("teleop,marginal", [(5e-324, 0.0), (1e-310, 0.0), (30.0, 30 - 1e-14)])
def test_a_saving_too_small_for_a_finite_count_is_data_not_an_overflow(teleop, marginal):
    # Found by tests/integration/test_fuzz.py: ?teleop_s_per_demo=5e-324 answered 500
    # (math.ceil(inf) raised OverflowError).
    result = break_even(fixed_s=1e300, marginal_s_per_demo=marginal, teleop_s_per_demo=teleop)
    assert result.demos is None and result.reason


@pytest.mark.parametrize("teleop", [0.0, -1.0, math.inf, math.nan])
def test_a_teleop_rate_that_is_not_positive_and_finite_is_misuse(teleop):
    with pytest.raises(ValueError, match="teleop_s_per_demo"):
        break_even(fixed_s=10.0, marginal_s_per_demo=1.0, teleop_s_per_demo=teleop)


def test_elapsed_span_runs_from_first_start_to_last_finish():
    t0 = datetime(2026, 1, 1, tzinfo=UTC)
    spans = [(t0, t0 + timedelta(seconds=10)), (t0 + timedelta(seconds=2), t0 + timedelta(
        seconds=25))]
    assert elapsed_span_s(spans) == 25.0
    assert elapsed_span_s([]) is None
    assert elapsed_span_s([(t0, None)]) is None
