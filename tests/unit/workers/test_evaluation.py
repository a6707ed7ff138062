"""Aggregating an evaluation's shard reports (services/workers/evaluation.py): episodes in
index order whichever shard ran them, successes and the Wilson interval over all of them,
failures by rubric stage, machine time and control steps summed."""

from __future__ import annotations

import pytest

from services.training.evaluate import wilson_interval
from services.workers.evaluation import aggregate_reports


def _episode(index: int, success: bool, stage: str | None = None) -> dict:
    return {"index": index, "success": success, "failed_stage": stage, "steps": 5}


def _shard(episodes: list[dict], machine_s: float) -> dict:
    return {
        "per_episode": episodes,
        "machine_s": machine_s,
        "cpu_s": machine_s / 2,
        "control_steps": 5 * len(episodes),
    }


def test_shard_reports_aggregate_into_one_report():
    shards = [
        _shard([_episode(2, False, "grasp"), _episode(3, True)], 4.0),
        _shard([_episode(0, True), _episode(1, False, "place")], 2.0),
        _shard([_episode(4, False, "grasp")], 1.0),
    ]
    report = aggregate_reports(shards, seed=7, max_steps=5)
    assert [e["index"] for e in report["per_episode"]] == [0, 1, 2, 3, 4]
    assert report["episodes"] == 5 and report["successes"] == 2
    assert report["success_rate"] == pytest.approx(0.4)
    lo, hi = wilson_interval(2, 5)
    assert report["wilson_interval"] == [round(lo, 4), round(hi, 4)]
    assert report["failures_by_stage"] == {"grasp": 2, "place": 1}
    assert list(report["failures_by_stage"]) == ["grasp", "place"]  # most common first
    assert report["machine_s"] == 7.0 and report["cpu_s"] == 3.5
    assert report["control_steps"] == 25 and report["control_steps_per_s"] == round(25 / 7, 3)
    assert (report["seed"], report["max_steps"], report["shards"]) == (7, 5, 3)


def test_an_empty_evaluation_has_the_whole_interval():
    report = aggregate_reports([], seed=0, max_steps=1)
    assert report["episodes"] == 0 and report["wilson_interval"] == [0.0, 1.0]
    assert report["control_steps_per_s"] is None
