"""View models of the dashboard pages, pure functions of the job report (`JobPublic`): the DAG
and the Gantt timeline as inline SVG, running shards with their ETA, reconstruction quality and
the acceptance funnel. No database, no store: the routes load, these shape."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime
from html import escape
from typing import Any

from services.workers.job_report import JobPublic, StageSummary

STATE_COLOURS = {
    "pending": "#d0d4da",
    "queued": "#9ec5fe",
    "running": "#ffd166",
    "succeeded": "#74c69d",
    "failed": "#e5383b",
    "cancelled": "#adb5bd",
}


def format_duration(seconds: float | None) -> str:
    """'—', '42 s', '3 min 20 s', '2 h 05 min'."""
    if seconds is None:
        return "—"
    seconds = max(round(seconds), 0)
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {(seconds % 3600) // 60:02d} min"


def format_age(created_at: datetime, now: datetime) -> str:
    return format_duration((now - created_at).total_seconds()) + " ago"


# ----------------------------------------------------------------------------- DAG


@dataclass(frozen=True)
class DagBox:
    stage: str
    state: str
    label: str  # shard counts by state, e.g. "3/5 succeeded, 2 running"
    error: str | None
    x: float
    y: float


@dataclass(frozen=True)
class DagDrawing:
    boxes: list[DagBox]
    edges: list[tuple[str, str]]  # (from stage, to stage)
    width: float
    height: float


_BOX_W, _BOX_H, _GAP_X, _GAP_Y, _PAD = 150.0, 46.0, 40.0, 16.0, 10.0


def shard_count_label(summary: StageSummary) -> str:
    done = summary.counts.get("succeeded", 0)
    parts = [f"{done}/{summary.shards} done"]
    for state in ("running", "queued", "failed", "cancelled"):
        if summary.counts.get(state):
            parts.append(f"{summary.counts[state]} {state}")
    return ", ".join(parts)


def dag_layout(stages: list[StageSummary]) -> DagDrawing:
    """Columns by depth (longest path from a root), rows in DAG order within a column."""
    depth: dict[str, int] = {}
    for summary in stages:  # the report lists stages in topological order
        depth[summary.stage] = 1 + max((depth.get(d, -1) for d in summary.after), default=-1)
    rows: Counter[int] = Counter()
    boxes = []
    for summary in stages:
        column = depth[summary.stage]
        row = rows[column]
        rows[column] += 1
        boxes.append(
            DagBox(
                summary.stage,
                summary.state,
                shard_count_label(summary),
                summary.error,
                _PAD + column * (_BOX_W + _GAP_X),
                _PAD + row * (_BOX_H + _GAP_Y),
            )
        )
    edges = [(dep, s.stage) for s in stages for dep in s.after if dep in depth]
    columns = 1 + max(depth.values(), default=0)
    height_rows = max(rows.values(), default=1)
    return DagDrawing(
        boxes,
        edges,
        2 * _PAD + columns * _BOX_W + (columns - 1) * _GAP_X,
        2 * _PAD + height_rows * _BOX_H + (height_rows - 1) * _GAP_Y,
    )


def dag_svg(stages: list[StageSummary]) -> str:
    """The DAG as inline SVG: one box per stage coloured by state with its shard counts; a
    failed stage has a red outline and its error as the box's tooltip."""
    drawing = dag_layout(stages)
    at = {b.stage: b for b in drawing.boxes}
    out = [
        f'<svg class="dag" xmlns="http://www.w3.org/2000/svg" width="{drawing.width:.0f}" '
        f'height="{drawing.height:.0f}" viewBox="0 0 {drawing.width:.0f} {drawing.height:.0f}" '
        'role="img" aria-label="stage graph">',
        '<defs><marker id="arrow" viewBox="0 0 10 10" refX="10" refY="5" markerWidth="6" '
        'markerHeight="6" orient="auto-start-reverse"><path d="M 0 0 L 10 5 L 0 10 z" '
        'fill="#6c757d"/></marker></defs>',
    ]
    for src, dst in drawing.edges:
        a, b = at[src], at[dst]
        x1, y1 = a.x + _BOX_W, a.y + _BOX_H / 2
        x2, y2 = b.x, b.y + _BOX_H / 2
        mid = (x1 + x2) / 2
        out.append(
            f'<path d="M {x1:.0f} {y1:.0f} C {mid:.0f} {y1:.0f}, {mid:.0f} {y2:.0f}, '
            f'{x2:.0f} {y2:.0f}" fill="none" stroke="#6c757d" marker-end="url(#arrow)"/>'
        )
    for box in drawing.boxes:
        failed = box.state == "failed"
        stroke = ' stroke="#9d0208" stroke-width="3"' if failed else ' stroke="#495057"'
        title = escape(box.error or f"{box.stage}: {box.state}")
        out.append(
            f'<g class="dag-stage state-{escape(box.state)}" data-stage="{escape(box.stage)}" '
            f'data-state="{escape(box.state)}"><title>{title}</title>'
            f'<rect x="{box.x:.0f}" y="{box.y:.0f}" width="{_BOX_W:.0f}" height="{_BOX_H:.0f}" '
            f'rx="6" fill="{STATE_COLOURS.get(box.state, "#ffffff")}"{stroke}/>'
            f'<text x="{box.x + 8:.0f}" y="{box.y + 18:.0f}" font-weight="bold">'
            f"{escape(box.stage)}</text>"
            f'<text x="{box.x + 8:.0f}" y="{box.y + 36:.0f}" font-size="11">'
            f"{escape(box.label)}</text></g>"
        )
    out.append("</svg>")
    return "".join(out)


# ----------------------------------------------------------------------------- Gantt


@dataclass(frozen=True)
class GanttBar:
    stage: str
    shard: int
    state: str
    start_s: float  # seconds since the job was created
    end_s: float  # finish, or now for a running shard


@dataclass(frozen=True)
class GanttChart:
    stages: list[str]  # one row per stage, in DAG order
    bars: list[GanttBar]
    span_s: float


def gantt_chart(report: JobPublic, now: datetime) -> GanttChart:
    """Every shard that started, as a bar from its start to its finish (or to `now` while it
    runs), in seconds since the job was created."""
    origin = report.created_at
    end = report.finished_at or now
    bars = []
    for row in report.stages:
        if row.started_at is None:
            continue
        finish = row.finished_at or (now if row.state == "running" else row.started_at)
        start_s = (row.started_at - origin).total_seconds()
        bars.append(
            GanttBar(
                row.stage,
                row.shard,
                row.state,
                start_s,
                max((finish - origin).total_seconds(), start_s),
            )
        )
    span = max([(end - origin).total_seconds(), *(b.end_s for b in bars), 1.0])
    return GanttChart([s.stage for s in report.stage_summary], bars, span)


_GANTT_LABEL_W, _GANTT_W, _GANTT_ROW = 110.0, 560.0, 22.0


def gantt_svg(chart: GanttChart) -> str:
    """The timeline as inline SVG: a row per stage, a bar per shard, a time axis in seconds."""
    row_of = {stage: i for i, stage in enumerate(chart.stages)}
    height = _GANTT_ROW * len(chart.stages) + 24
    width = _GANTT_LABEL_W + _GANTT_W + 10
    scale = _GANTT_W / chart.span_s
    out = [
        f'<svg class="gantt" xmlns="http://www.w3.org/2000/svg" width="{width:.0f}" '
        f'height="{height:.0f}" viewBox="0 0 {width:.0f} {height:.0f}" role="img" '
        'aria-label="shard timeline">'
    ]
    for stage, i in row_of.items():
        y = i * _GANTT_ROW
        out.append(
            f'<text x="0" y="{y + 15:.0f}" font-size="12">{escape(stage)}</text>'
            f'<line x1="{_GANTT_LABEL_W:.0f}" x2="{width:.0f}" y1="{y + _GANTT_ROW:.0f}" '
            f'y2="{y + _GANTT_ROW:.0f}" stroke="#eee"/>'
        )
    for bar in chart.bars:
        if bar.stage not in row_of:
            continue
        y = row_of[bar.stage] * _GANTT_ROW + 3
        x = _GANTT_LABEL_W + bar.start_s * scale
        w = max((bar.end_s - bar.start_s) * scale, 2.0)
        out.append(
            f'<rect class="gantt-bar" data-stage="{escape(bar.stage)}" data-shard="{bar.shard}" '
            f'x="{x:.1f}" y="{y:.0f}" width="{w:.1f}" height="{_GANTT_ROW - 6:.0f}" '
            f'fill="{STATE_COLOURS.get(bar.state, "#ccc")}" stroke="#495057" stroke-width="0.5">'
            f"<title>{escape(bar.stage)}[{bar.shard}] {escape(bar.state)}: "
            f"{bar.start_s:.1f} s to {bar.end_s:.1f} s</title></rect>"
        )
    axis_y = _GANTT_ROW * len(chart.stages) + 16
    for k in range(5):
        t = chart.span_s * k / 4
        x = _GANTT_LABEL_W + t * scale
        out.append(
            f'<text x="{x:.0f}" y="{axis_y:.0f}" font-size="10" text-anchor="middle">'
            f"{escape(format_duration(t))}</text>"
        )
    out.append("</svg>")
    return "".join(out)


# ----------------------------------------------------------------------------- progress


@dataclass(frozen=True)
class RunningShard:
    stage: str
    shard: int
    progress: float | None
    message: str
    worker_id: str | None
    stage_eta: str  # the whole stage's ETA (StageSummary.eta_s), formatted


def running_shards(report: JobPublic) -> list[RunningShard]:
    eta = {s.stage: s.eta_s for s in report.stage_summary}
    return [
        RunningShard(
            row.stage,
            row.shard,
            row.progress,
            row.progress_message or "",
            row.worker_id,
            format_duration(eta.get(row.stage)),
        )
        for row in report.stages
        if row.state == "running"
    ]


def shards_done_fraction(done: int, total: int) -> float:
    return done / total if total else 0.0


# ----------------------------------------------------------------------------- quality


@dataclass(frozen=True)
class QualityRow:
    label: str
    value: str


def _dig(data: dict[str, Any] | None, *path: str) -> Any:
    for key in path:
        if not isinstance(data, dict):
            return None
        data = data.get(key)
    return data


def _fmt(value: Any, unit: str = "", digits: int = 2) -> str | None:
    if value is None:
        return None
    if isinstance(value, float):
        return f"{value:.{digits}f}{unit}"
    return f"{value}{unit}"


def reconstruction_quality(report: JobPublic) -> list[QualityRow]:
    """What reconstruct / align / decompose measured: registered frames, reprojection errors,
    the robot-appearance residual, the two alignment estimates' disagreement, held-out and
    capture-view PSNR. Rows whose stage has not recorded them yet are left out."""
    metrics = {r.stage: r.metrics for r in report.stages if r.state == "succeeded" and r.shard == 0}
    rec, align, dec = metrics.get("reconstruct"), metrics.get("align"), metrics.get("decompose")
    sfm = _dig(rec, "sfm")
    registered = None
    if sfm and sfm.get("frames") is not None:
        registered = f"{sfm.get('registered')} / {sfm.get('frames')}"
        if sfm.get("registered_fraction") is not None:
            registered += f" ({100 * sfm['registered_fraction']:.0f} %)"
    disagreement = _dig(align, "disagreement")
    disagree_text = None
    if disagreement:
        disagree_text = (
            f"{1000 * disagreement.get('translation_m', 0.0):.1f} mm, "
            f"{disagreement.get('rotation_deg', 0.0):.2f} deg, "
            f"scale {100 * disagreement.get('scale_error', 0.0):.2f} %"
        )
    candidates = [
        ("registered frames", registered),
        ("SfM reprojection error", _fmt(_dig(sfm, "mean_reprojection_error_px"), " px")),
        ("SfM points", _fmt(_dig(sfm, "points"))),
        ("alignment method", _fmt(_dig(align, "method"))),
        ("anchor reprojection error", _fmt(_dig(align, "anchor", "reprojection_rms_px"), " px")),
        ("robot-appearance residual", _fmt(_dig(align, "robot", "residual_rms_mm"), " mm", 1)),
        ("robot-appearance inlier ratio", _fmt(_dig(align, "robot", "inlier_ratio"))),
        ("estimates' disagreement", disagree_text),
        ("held-out PSNR", _fmt(_dig(rec, "splat", "heldout_psnr"), " dB", 1)),
        ("capture-view PSNR", _fmt(_dig(dec, "capture_view_psnr_db"), " dB", 1)),
    ]
    return [QualityRow(label, value) for label, value in candidates if value is not None]


# ----------------------------------------------------------------------------- funnel


@dataclass
class AcceptanceFunnel:
    """TAMP source demos and augmentation trials: how many were tried, how many kept, and why
    the others were rejected (by reason and by the rubric stage that failed)."""

    tamp_requested: int = 0
    tamp_attempts: int = 0
    tamp_demos: int = 0
    tamp_failures: dict[str, int] = field(default_factory=dict)
    augment_trials: int = 0
    augment_accepted: int = 0
    augment_rejections: dict[str, int] = field(default_factory=dict)
    augment_rubric_failures: dict[str, int] = field(default_factory=dict)

    @property
    def empty(self) -> bool:
        return not (self.tamp_attempts or self.augment_trials)


def acceptance_funnel(
    report: JobPublic, augment_reports: list[dict[str, Any]] | None = None
) -> AcceptanceFunnel:
    """Sums the succeeded tamp and augment shards' metrics; `augment_reports` (the shards'
    report.json) add the rubric stage each rejected trial failed at."""
    funnel = AcceptanceFunnel()
    tamp_failures: Counter[str] = Counter()
    rejections: Counter[str] = Counter()
    rubric: Counter[str] = Counter()
    for row in report.stages:
        if row.state != "succeeded":
            continue
        m = row.metrics or {}
        if row.stage == "tamp":
            funnel.tamp_requested += int(m.get("requested", 0))
            funnel.tamp_attempts += int(m.get("attempts", 0))
            funnel.tamp_demos += int(m.get("demos", 0))
            tamp_failures.update({k: int(v) for k, v in (m.get("failure_reasons") or {}).items()})
        elif row.stage == "augment":
            funnel.augment_trials += int(m.get("trials", 0))
            funnel.augment_accepted += int(m.get("accepted", 0))
            rejections.update({k: int(v) for k, v in (m.get("rejections_by_reason") or {}).items()})
    for body in augment_reports or []:
        rubric.update({k: int(v) for k, v in (body.get("rubric_stage_failures") or {}).items()})
    funnel.tamp_failures = dict(tamp_failures.most_common())
    funnel.augment_rejections = dict(rejections.most_common())
    funnel.augment_rubric_failures = dict(rubric.most_common())
    return funnel
