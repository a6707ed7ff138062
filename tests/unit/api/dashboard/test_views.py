"""Unit tests of the dashboard's view models (services/api/dashboard/views.py) and the ETA in
the job report (services/workers/job_report.py): ETA, Gantt bars, DAG layout and drawing,
reconstruction quality rows and the acceptance funnel."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from xml.etree import ElementTree

import pytest

from services.api.dashboard import views
from services.store.models import StageRun
from services.workers.job_report import (
    CostsPublic,
    JobPublic,
    StagePublic,
    StageSummary,
    UploadPublic,
    stage_eta_s,
)

T0 = datetime(2026, 3, 1, 12, 0, tzinfo=UTC)


def _row(state: str, *, wall_s=None, started_s=None, progress=None) -> StageRun:
    return StageRun(
        stage="tamp",
        shard=0,
        state=state,
        wall_s=wall_s,
        started_at=None if started_s is None else T0 + timedelta(seconds=started_s),
        progress=progress,
    )


def test_eta_is_remaining_shards_times_the_median_finished_shard():
    rows = [_row("succeeded", wall_s=w) for w in (10.0, 30.0, 20.0)]
    rows += [_row("queued"), _row("pending")]
    assert stage_eta_s(rows, 5, T0) == pytest.approx(2 * 20.0)


def test_eta_counts_what_a_running_shard_has_left():
    rows = [_row("succeeded", wall_s=20.0), _row("running", started_s=0, progress=0.25)]
    assert stage_eta_s([*rows, _row("pending")], 3, T0 + timedelta(seconds=5)) == pytest.approx(
        20.0 + 0.75 * 20.0
    )
    no_progress = [_row("succeeded", wall_s=20.0), _row("running", started_s=0)]
    assert stage_eta_s(no_progress, 2, T0 + timedelta(seconds=8)) == pytest.approx(12.0)


def test_eta_without_a_finished_shard_extrapolates_the_running_ones():
    rows = [_row("running", started_s=0, progress=0.5), _row("pending")]
    # 10 s for half a shard -> 20 s a shard: one waiting (20 s) + half of the running one (10 s)
    assert stage_eta_s(rows, 2, T0 + timedelta(seconds=10)) == pytest.approx(30.0)
    assert stage_eta_s([_row("running", started_s=0, progress=0.01)], 1, T0) is None
    assert stage_eta_s([_row("succeeded", wall_s=3.0)], 1, T0) is None  # nothing left


def _summary(stage, state, after=(), shards=1, counts=None, error=None) -> StageSummary:
    return StageSummary(
        stage=stage,
        shards=shards,
        state=state,
        counts=counts or {state: shards},
        after=list(after),
        error=error,
    )


def _stage(stage, shard, state, start=None, end=None, metrics=None) -> StagePublic:
    at = lambda s: None if s is None else T0 + timedelta(seconds=s)  # noqa: E731
    return StagePublic(
        stage=stage,
        shard=shard,
        queue="q",
        state=state,
        attempts=1,
        deliveries=1,
        worker_id=None,
        started_at=at(start),
        finished_at=at(end),
        wall_s=None,
        cpu_s=None,
        error=None,
        metrics=metrics or {},
    )


def _report(stages: list[StagePublic], summary: list[StageSummary], **kw) -> JobPublic:
    return JobPublic(
        id="job1",
        status=kw.get("status", "running"),
        instruction="stack",
        error=None,
        created_at=T0,
        updated_at=T0,
        finished_at=kw.get("finished_at"),
        upload=UploadPublic(filename="v.mp4", size=1, sha256="0", probe={}),
        stage_summary=summary,
        stages=stages,
        costs=CostsPublic(
            human_seconds=0,
            human_by_category={},
            machine_wall_seconds=0,
            machine_cpu_seconds=0,
            entries=[],
        ),
    )


SUMMARY = [
    _summary("ingest", "succeeded"),
    _summary("taskspec", "succeeded"),
    _summary("reconstruct", "failed", ("ingest",), error="registered fraction 0.42 < 0.80"),
    _summary("tamp", "pending", ("reconstruct", "taskspec"), shards=3, counts={"pending": 3}),
]


def test_dag_layout_puts_each_stage_right_of_what_it_waits_for():
    drawing = views.dag_layout(SUMMARY)
    x = {b.stage: b.x for b in drawing.boxes}
    assert x["ingest"] == x["taskspec"] < x["reconstruct"] < x["tamp"]
    assert set(drawing.edges) == {
        ("ingest", "reconstruct"),
        ("reconstruct", "tamp"),
        ("taskspec", "tamp"),
    }
    labels = {b.stage: b.label for b in drawing.boxes}
    assert labels["tamp"] == "0/3 done" and labels["ingest"] == "1/1 done"


def test_dag_svg_highlights_the_failed_stage_with_its_error():
    svg = views.dag_svg(SUMMARY)
    root = ElementTree.fromstring(svg)
    ns = "{http://www.w3.org/2000/svg}"
    groups = {g.get("data-stage"): g for g in root.iter(ns + "g") if g.get("data-stage")}
    assert set(groups) == {"ingest", "taskspec", "reconstruct", "tamp"}
    failed = groups["reconstruct"]
    assert failed.get("data-state") == "failed"
    assert failed.find(ns + "title").text == "registered fraction 0.42 < 0.80"
    assert failed.find(ns + "rect").get("stroke-width") == "3"
    assert groups["ingest"].find(ns + "rect").get("stroke-width") is None
    assert len(list(root.iter(ns + "path"))) == 3 + 1  # three edges + the arrow head


def test_gantt_bars_run_from_start_to_finish_or_now():
    stages = [
        _stage("ingest", 0, "succeeded", 2, 7),
        _stage("tamp", 0, "running", 8),
        _stage("tamp", 1, "pending"),
    ]
    chart = views.gantt_chart(_report(stages, SUMMARY), T0 + timedelta(seconds=20))
    bars = {(b.stage, b.shard): b for b in chart.bars}
    assert set(bars) == {("ingest", 0), ("tamp", 0)}  # a shard that never started has no bar
    assert (bars["ingest", 0].start_s, bars["ingest", 0].end_s) == (2.0, 7.0)
    assert (bars["tamp", 0].start_s, bars["tamp", 0].end_s) == (8.0, 20.0)
    assert chart.span_s == 20.0 and chart.stages[0] == "ingest"
    root = ElementTree.fromstring(views.gantt_svg(chart))
    rects = list(root.iter("{http://www.w3.org/2000/svg}rect"))
    widths = {r.get("data-stage"): float(r.get("width")) for r in rects}
    assert widths["tamp"] == pytest.approx(12 / 5 * widths["ingest"], rel=1e-3)


def test_quality_rows_come_from_the_stage_metrics():
    stages = [
        _stage(
            "reconstruct",
            0,
            "succeeded",
            metrics={
                "sfm": {
                    "frames": 40,
                    "registered": 38,
                    "registered_fraction": 0.95,
                    "mean_reprojection_error_px": 0.61,
                },
                "splat": {"heldout_psnr": 24.3},
            },
        ),
        _stage(
            "align",
            0,
            "succeeded",
            metrics={
                "method": "both",
                "robot": {"residual_rms_mm": 4.2, "inlier_ratio": 0.8},
                "disagreement": {"translation_m": 0.003, "rotation_deg": 0.4, "scale_error": 0.01},
            },
        ),
        _stage("decompose", 0, "succeeded", metrics={"capture_view_psnr_db": 21.04}),
    ]
    rows = {q.label: q.value for q in views.reconstruction_quality(_report(stages, SUMMARY))}
    assert rows["registered frames"] == "38 / 40 (95 %)"
    assert rows["SfM reprojection error"] == "0.61 px"
    assert rows["robot-appearance residual"] == "4.2 mm"
    assert rows["estimates' disagreement"] == "3.0 mm, 0.40 deg, scale 1.00 %"
    assert rows["held-out PSNR"] == "24.3 dB" and rows["capture-view PSNR"] == "21.0 dB"
    assert views.reconstruction_quality(_report([], SUMMARY)) == []


def test_funnel_sums_tamp_and_augment_shards_and_rubric_stages():
    stages = [
        _stage(
            "tamp",
            0,
            "succeeded",
            metrics={"attempts": 12, "demos": 10, "requested": 10, "failure_reasons": {"ik": 2}},
        ),
        _stage("tamp", 1, "failed", metrics={"attempts": 99, "demos": 0}),
        _stage(
            "augment",
            0,
            "succeeded",
            metrics={
                "trials": 50,
                "accepted": 30,
                "rejections_by_reason": {"collision": 15, "rubric": 5},
            },
        ),
        _stage(
            "augment",
            1,
            "succeeded",
            metrics={"trials": 50, "accepted": 35, "rejections_by_reason": {"collision": 15}},
        ),
    ]
    funnel = views.acceptance_funnel(
        _report(stages, SUMMARY),
        [
            {"rubric_stage_failures": {"grasp": 3}},
            {"rubric_stage_failures": {"grasp": 1, "place": 2}},
        ],
    )
    assert (funnel.tamp_attempts, funnel.tamp_demos, funnel.tamp_failures) == (12, 10, {"ik": 2})
    assert (funnel.augment_trials, funnel.augment_accepted) == (100, 65)
    assert funnel.augment_rejections == {"collision": 30, "rubric": 5}
    assert funnel.augment_rubric_failures == {"grasp": 4, "place": 2}
    assert not funnel.empty and views.acceptance_funnel(_report([], SUMMARY)).empty


def test_durations_read_as_people_write_them():
    assert views.format_duration(None) == "—"
    assert views.format_duration(42.4) == "42 s"
    assert views.format_duration(200) == "3 min 20 s"
    assert views.format_duration(7500) == "2 h 05 min"
