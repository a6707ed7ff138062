"""The costs view of a job and of a tenant, built from the records: human and machine seconds,
the fixed/marginal split, break-even against teleoperation, the CSV rows, and the cost plot
(cumulative seconds against demonstrations) drawn as a hand-written SVG."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Sequence
from datetime import datetime
from typing import Literal
from xml.sax.saxutils import escape

from pydantic import BaseModel
from sqlalchemy.orm import Session

from services.core.costs import (
    DEFAULT_TELEOP_S_PER_DEMO,
    FIXED_STAGES,
    MARGINAL_STAGES,
    break_even,
    elapsed_span_s,
    machine_seconds_by_stage,
    split_costs,
)
from services.core.dag import TERMINAL_JOB_STATES
from services.store import repo
from services.store.models import CostEntry, Job, StageRun

DemosBasis = Literal["published_episodes", "rendered_episodes", "target_demos", "none"]
PLOT_TELEOP_S_PER_DEMO = (12.0, 30.0, 60.0)

COST_NOTES = (
    "fixed_s = human seconds (capture, calibration, task specification) + machine wall seconds "
    "of " + ", ".join(FIXED_STAGES) + ": everything before the first demonstration, as the "
    "paper's Fig. 5 charges it",
    "marginal_s_per_demo = machine wall seconds of " + ", ".join(MARGINAL_STAGES) + " / "
    "accepted demonstrations (the paper leaves dataset writing out; here assemble and publish "
    "are in)",
    "machine seconds are summed over shards and attempts (failed attempts included): on one "
    "worker they equal elapsed time, on many they are more than the elapsed wall-clock, which "
    "wall_clock reports apart",
)


class StageCostPublic(BaseModel):
    stage: str
    part: Literal["fixed", "marginal", "other"]
    wall_s: float
    cpu_s: float
    gpu_s: float | None  # None: no shard of the stage recorded GPU time


class DemosPublic(BaseModel):
    """The demonstrations the marginal part is divided by, and where the count comes from."""

    count: int
    basis: DemosBasis
    description: str


class BreakEvenPublic(BaseModel):
    demos: int | None
    fixed_s: float
    marginal_s_per_demo: float | None
    teleop_s_per_demo: float
    formula: str
    reason: str | None


class FixedCostPublic(BaseModel):
    stages: list[str]
    human_s: float
    machine_wall_s: float
    machine_cpu_s: float
    total_s: float  # human_s + machine_wall_s


class MarginalCostPublic(BaseModel):
    stages: list[str]
    machine_wall_s: float
    machine_cpu_s: float
    wall_s_per_demo: float | None
    cpu_s_per_demo: float | None


class WallClockPublic(BaseModel):
    """Elapsed time (first start to last finish of the part's shards), not machine-seconds:
    with shards in parallel this is less than the machine wall seconds."""

    fixed_elapsed_s: float | None
    marginal_elapsed_s: float | None
    fixed_s: float | None  # human_s + fixed_elapsed_s
    marginal_s_per_demo: float | None
    break_even: BreakEvenPublic | None


class JobCostsPublic(BaseModel):
    job_id: str
    status: str
    created_at: datetime
    human_seconds: float
    human_by_category: dict[str, float]
    machine_wall_s: float
    machine_cpu_s: float
    machine_gpu_s: float | None
    machine_by_stage: list[StageCostPublic]
    accepted_demos: DemosPublic
    fixed: FixedCostPublic
    marginal: MarginalCostPublic
    other_machine_wall_s: float  # stages in neither part (priced in neither)
    break_even: BreakEvenPublic  # machine-seconds basis
    wall_clock: WallClockPublic
    notes: list[str]


class JobCostRow(BaseModel):
    """One job in a costs listing and one CSV row; the field order is the CSV column order."""

    job_id: str
    status: str
    created_at: datetime
    human_s: float
    machine_wall_s: float
    machine_cpu_s: float
    machine_gpu_s: float | None
    fixed_s: float
    fixed_machine_wall_s: float
    marginal_machine_wall_s: float
    marginal_s_per_demo: float | None
    accepted_demos: int
    accepted_demos_basis: DemosBasis
    teleop_s_per_demo: float
    break_even_demos: int | None


CSV_COLUMNS: tuple[str, ...] = tuple(JobCostRow.model_fields)


class CostTotalsPublic(BaseModel):
    jobs: int
    human_s: float
    machine_wall_s: float
    machine_cpu_s: float
    fixed_s: float
    marginal_machine_wall_s: float
    accepted_demos: int


class TenantCostsPublic(BaseModel):
    since: datetime | None
    until: datetime | None
    teleop_s_per_demo: float
    totals: CostTotalsPublic
    items: list[JobCostRow]


def accepted_demos(job: Job, rows: Iterable[StageRun]) -> DemosPublic:
    """The published dataset's episodes; while there is none, the episodes rendered so far;
    before any, the target of a job still running; otherwise none."""
    rows = list(rows)
    published = [r for r in rows if r.stage == "publish" and r.state == "succeeded"]
    if published and "episodes" in published[0].metrics:
        return DemosPublic(
            count=int(published[0].metrics["episodes"]),
            basis="published_episodes",
            description="episodes in the published dataset",
        )
    rendered = sum(
        int(r.metrics.get("episodes", 0))
        for r in rows
        if r.stage == "render" and r.state == "succeeded"
    )
    if rendered > 0:
        return DemosPublic(
            count=rendered,
            basis="rendered_episodes",
            description="episodes rendered so far (no published dataset yet): an estimate",
        )
    if job.status not in TERMINAL_JOB_STATES:
        target = int(job.manifest.get("generation", {}).get("target_demos", 0))
        return DemosPublic(
            count=target,
            basis="target_demos",
            description="the job's target_demos (nothing rendered yet): an estimate",
        )
    return DemosPublic(
        count=0, basis="none", description=f"the job is {job.status} and rendered no episodes"
    )


def _break_even_public(fixed_s: float, marginal: float | None, teleop: float) -> BreakEvenPublic:
    result = break_even(
        fixed_s=fixed_s, marginal_s_per_demo=marginal, teleop_s_per_demo=teleop
    )
    return BreakEvenPublic(
        demos=result.demos,
        fixed_s=result.fixed_s,
        marginal_s_per_demo=result.marginal_s_per_demo,
        teleop_s_per_demo=result.teleop_s_per_demo,
        formula=result.formula,
        reason=result.reason,
    )


def _wall_clock(
    rows: Sequence[StageRun], human_s: float, demos: int, teleop: float
) -> WallClockPublic:
    def span(stages: tuple[str, ...]) -> float | None:
        return elapsed_span_s((r.started_at, r.finished_at) for r in rows if r.stage in stages)

    fixed_elapsed, marginal_elapsed = span(FIXED_STAGES), span(MARGINAL_STAGES)
    fixed_s = round(human_s + fixed_elapsed, 4) if fixed_elapsed is not None else None
    per_demo = (
        round(marginal_elapsed / demos, 6) if marginal_elapsed is not None and demos > 0 else None
    )
    return WallClockPublic(
        fixed_elapsed_s=fixed_elapsed,
        marginal_elapsed_s=marginal_elapsed,
        fixed_s=fixed_s,
        marginal_s_per_demo=per_demo,
        break_even=_break_even_public(fixed_s, per_demo, teleop) if fixed_s is not None else None,
    )


def build_job_costs(
    job: Job,
    rows: Sequence[StageRun],
    entries: Sequence[CostEntry],
    *,
    teleop_s_per_demo: float = DEFAULT_TELEOP_S_PER_DEMO,
) -> JobCostsPublic:
    """The costs view of one job from its stage rows and cost entries (no session needed)."""
    demos = accepted_demos(job, rows)
    split = split_costs(entries, demos.count)
    stages = machine_seconds_by_stage(entries)
    gpu = [s.gpu_s for s in stages if s.gpu_s is not None]
    human: dict[str, float] = {}
    for e in entries:
        if e.kind == "human":
            human[e.category] = round(human.get(e.category, 0.0) + e.seconds, 4)
    return JobCostsPublic(
        job_id=job.id,
        status=job.status,
        created_at=job.created_at,
        human_seconds=split.human_s,
        human_by_category=human,
        machine_wall_s=round(sum(s.wall_s for s in stages), 4),
        machine_cpu_s=round(sum(s.cpu_s for s in stages), 4),
        machine_gpu_s=round(sum(gpu), 4) if gpu else None,
        machine_by_stage=[StageCostPublic(**vars(s)) for s in stages],
        accepted_demos=demos,
        fixed=FixedCostPublic(
            stages=list(FIXED_STAGES),
            human_s=split.human_s,
            machine_wall_s=split.fixed_machine_wall_s,
            machine_cpu_s=split.fixed_machine_cpu_s,
            total_s=split.fixed_s,
        ),
        marginal=MarginalCostPublic(
            stages=list(MARGINAL_STAGES),
            machine_wall_s=split.marginal_machine_wall_s,
            machine_cpu_s=split.marginal_machine_cpu_s,
            wall_s_per_demo=split.marginal_s_per_demo,
            cpu_s_per_demo=split.marginal_cpu_s_per_demo,
        ),
        other_machine_wall_s=split.other_machine_wall_s,
        break_even=_break_even_public(split.fixed_s, split.marginal_s_per_demo, teleop_s_per_demo),
        wall_clock=_wall_clock(rows, split.human_s, demos.count, teleop_s_per_demo),
        notes=list(COST_NOTES),
    )


def job_costs(
    session: Session, job: Job, *, teleop_s_per_demo: float = DEFAULT_TELEOP_S_PER_DEMO
) -> JobCostsPublic:
    """The costs view of `job` (already checked to be the caller's) from its records."""
    return build_job_costs(
        job,
        list(job.stages),
        repo.list_costs(session, job_id=job.id),
        teleop_s_per_demo=teleop_s_per_demo,
    )


def job_cost_row(costs: JobCostsPublic) -> JobCostRow:
    return JobCostRow(
        job_id=costs.job_id,
        status=costs.status,
        created_at=costs.created_at,
        human_s=costs.human_seconds,
        machine_wall_s=costs.machine_wall_s,
        machine_cpu_s=costs.machine_cpu_s,
        machine_gpu_s=costs.machine_gpu_s,
        fixed_s=costs.fixed.total_s,
        fixed_machine_wall_s=costs.fixed.machine_wall_s,
        marginal_machine_wall_s=costs.marginal.machine_wall_s,
        marginal_s_per_demo=costs.marginal.wall_s_per_demo,
        accepted_demos=costs.accepted_demos.count,
        accepted_demos_basis=costs.accepted_demos.basis,
        teleop_s_per_demo=costs.break_even.teleop_s_per_demo,
        break_even_demos=costs.break_even.demos,
    )


def tenant_costs(
    session: Session,
    *,
    tenant_id: str,
    since: datetime | None,
    until: datetime | None,
    teleop_s_per_demo: float = DEFAULT_TELEOP_S_PER_DEMO,
) -> TenantCostsPublic:
    """One row per job of the tenant created in [since, until), and their totals."""
    jobs = repo.list_jobs_created_between(session, tenant_id=tenant_id, since=since, until=until)
    entries = repo.list_costs_of_jobs(session, job_ids=[j.id for j in jobs])
    rows = [
        job_cost_row(
            build_job_costs(
                job, list(job.stages), entries[job.id], teleop_s_per_demo=teleop_s_per_demo
            )
        )
        for job in jobs
    ]
    return TenantCostsPublic(
        since=since,
        until=until,
        teleop_s_per_demo=teleop_s_per_demo,
        totals=CostTotalsPublic(
            jobs=len(rows),
            human_s=round(sum(r.human_s for r in rows), 4),
            machine_wall_s=round(sum(r.machine_wall_s for r in rows), 4),
            machine_cpu_s=round(sum(r.machine_cpu_s for r in rows), 4),
            fixed_s=round(sum(r.fixed_s for r in rows), 4),
            marginal_machine_wall_s=round(sum(r.marginal_machine_wall_s for r in rows), 4),
            accepted_demos=sum(r.accepted_demos for r in rows),
        ),
        items=rows,
    )


def cost_rows_csv(rows: Iterable[JobCostRow]) -> str:
    """CSV text: a header row of CSV_COLUMNS, then one row per job (empty cell for None)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\r\n")
    writer.writerow(CSV_COLUMNS)
    for row in rows:
        data = row.model_dump(mode="json")
        writer.writerow(["" if data[c] is None else data[c] for c in CSV_COLUMNS])
    return out.getvalue()


# ---- the cost plot --------------------------------------------------------------------------

_WIDTH, _HEIGHT = 780, 440
_LEFT, _RIGHT, _TOP, _BOTTOM = 78, 260, 36, 56
_JOB_COLOUR = "#1f5fa8"
_TELEOP_COLOURS = {12.0: "#2e9d4a", 30.0: "#e08a00", 60.0: "#c0392b"}


def _nice_step(span: float, *, whole: bool, ticks: int = 5) -> float:
    """A 1/2/2.5/5 x 10^k step giving about `ticks` intervals; `whole`: at least 1, no 2.5."""
    raw = span / ticks
    magnitude = 10 ** math.floor(math.log10(raw))
    for factor in (1, 2, 5, 10) if whole else (1, 2, 2.5, 5, 10):
        if raw <= factor * magnitude:
            return max(factor * magnitude, 1.0) if whole else factor * magnitude
    return 10 * magnitude


def _nice_ticks(upper: float, *, whole: bool = False) -> list[float]:
    step = _nice_step(upper, whole=whole)
    count = math.ceil(upper / step - 1e-9)
    return [round(i * step, 10) for i in range(count + 1)]


def _fmt(value: float) -> str:
    if abs(value) >= 10_000:
        return f"{value / 1000:g}k"
    return f"{value:g}"


def cost_plot_svg(costs: JobCostsPublic) -> str:
    """Cumulative cost in seconds against the number of demonstrations: this job's
    fixed_s + n x marginal_s_per_demo (machine-seconds basis, human time in the fixed part)
    and teleoperation at 12 / 30 / 60 s per demo, each crossing marked and labelled with its
    break-even count. A standalone SVG document (image/svg+xml)."""
    fixed = costs.break_even.fixed_s
    marginal = costs.break_even.marginal_s_per_demo
    crossings = [
        (rate, break_even(fixed_s=fixed, marginal_s_per_demo=marginal, teleop_s_per_demo=rate))
        for rate in PLOT_TELEOP_S_PER_DEMO
    ]
    exact = {  # where the two lines meet (n* is its ceiling)
        rate: fixed / (rate - marginal) for rate, be in crossings if be.demos is not None
    }
    # Wide enough to show every crossing well apart (or, with none, this job's count); tall
    # enough for the crossings and this job's line. Steeper teleop lines are clipped.
    if exact:
        n_max = max(10.0, 2.0 * max(exact.values()))
    else:
        n_max = max(10.0, 1.2 * costs.accepted_demos.count)
    x_ticks = _nice_ticks(n_max, whole=True)  # demonstrations are whole
    n_max = x_ticks[-1]

    def job_cost(n: float) -> float:
        return fixed + n * (marginal or 0.0)

    y_max = 1.05 * max(1.0, job_cost(n_max), 2.0 * job_cost(max(exact.values(), default=0.0)))
    y_ticks = _nice_ticks(y_max)
    y_max = y_ticks[-1]
    plot_w, plot_h = _WIDTH - _LEFT - _RIGHT, _HEIGHT - _TOP - _BOTTOM

    def px(n: float) -> float:
        return round(_LEFT + plot_w * n / n_max, 2)

    def py(seconds: float) -> float:
        return round(_TOP + plot_h * (1 - seconds / y_max), 2)

    title = f"Cost of job {costs.job_id}: generation against teleoperation"
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{_WIDTH}" height="{_HEIGHT}" '
        f'viewBox="0 0 {_WIDTH} {_HEIGHT}" role="img" font-family="sans-serif" font-size="12">',
        f"<title>{escape(title)}</title>",
        f'<rect x="0" y="0" width="{_WIDTH}" height="{_HEIGHT}" fill="#ffffff"/>',
        f'<defs><clipPath id="plot-area"><rect x="{_LEFT}" y="{_TOP}" width="{plot_w}" '
        f'height="{plot_h}"/></clipPath></defs>',
        f'<g class="axes" stroke="#333333" stroke-width="1">'
        f'<line x1="{_LEFT}" y1="{py(0)}" x2="{px(n_max)}" y2="{py(0)}"/>'
        f'<line x1="{_LEFT}" y1="{py(0)}" x2="{_LEFT}" y2="{py(y_max)}"/></g>',
    ]
    for n in x_ticks:
        parts.append(
            f'<g class="tick x"><line x1="{px(n)}" y1="{py(0)}" x2="{px(n)}" y2="{py(0) + 5}" '
            f'stroke="#333333"/><text x="{px(n)}" y="{py(0) + 18}" text-anchor="middle">'
            f"{_fmt(n)}</text></g>"
        )
    for seconds in y_ticks:
        parts.append(
            f'<g class="tick y"><line x1="{_LEFT - 5}" y1="{py(seconds)}" x2="{px(n_max)}" '
            f'y2="{py(seconds)}" stroke="#e5e5e5"/><text x="{_LEFT - 8}" y="{py(seconds) + 4}" '
            f'text-anchor="end">{_fmt(seconds)}</text></g>'
        )
    parts.append(
        f'<text class="label x" x="{_LEFT + plot_w / 2}" y="{_HEIGHT - 14}" '
        f'text-anchor="middle">demonstrations</text>'
        f'<text class="label y" x="18" y="{_TOP + plot_h / 2}" text-anchor="middle" '
        f'transform="rotate(-90 18 {_TOP + plot_h / 2})">cumulative cost (s)</text>'
    )
    parts.append('<g class="series-area" clip-path="url(#plot-area)">')
    count = costs.accepted_demos.count
    if 0 < count <= n_max:
        parts.append(
            f'<line class="accepted" x1="{px(count)}" y1="{py(0)}" x2="{px(count)}" '
            f'y2="{py(y_max)}" stroke="#888888" stroke-dasharray="2 3"/>'
            f'<text class="accepted" x="{px(count) - 4}" y="{_TOP + 12}" text-anchor="end" '
            f'fill="#555555">{count} demos ({escape(costs.accepted_demos.basis)})</text>'
        )
    for rate in PLOT_TELEOP_S_PER_DEMO:
        parts.append(
            f'<line class="series teleop" data-teleop-s-per-demo="{rate:g}" x1="{px(0)}" '
            f'y1="{py(0)}" x2="{px(n_max)}" y2="{py(rate * n_max)}" '
            f'stroke="{_TELEOP_COLOURS[rate]}" stroke-width="2" stroke-dasharray="6 4"/>'
        )
    if marginal is not None:
        parts.append(
            f'<line class="series job" x1="{px(0)}" y1="{py(fixed)}" x2="{px(n_max)}" '
            f'y2="{py(job_cost(n_max))}" stroke="{_JOB_COLOUR}" stroke-width="2.5"/>'
        )
    else:
        parts.append(
            f'<circle class="series job" cx="{px(0)}" cy="{py(fixed)}" r="4" '
            f'fill="{_JOB_COLOUR}"/>'
            f'<text class="note" x="{_LEFT + 8}" y="{_TOP + 14}">marginal cost unknown: no '
            f"accepted demonstrations yet</text>"
        )
    parts.append("</g>")
    for i, (rate, be) in enumerate(crossings):
        if be.demos is None:
            continue
        x, y = px(exact[rate]), py(job_cost(exact[rate]))
        label_y = y + 20 + 14 * i if i % 2 else y - 10 - 14 * i  # staggered: no overlaps
        parts.append(
            f'<g class="crossing" data-teleop-s-per-demo="{rate:g}" data-demos="{be.demos}">'
            f'<circle cx="{x}" cy="{y}" r="5" fill="none" stroke="{_TELEOP_COLOURS[rate]}" '
            f'stroke-width="2"/><text x="{x + 8}" y="{label_y}" '
            f'fill="{_TELEOP_COLOURS[rate]}">n*={be.demos}</text></g>'
        )
    legend_x, legend_y = _WIDTH - _RIGHT + 14, _TOP + 6
    job_label = (
        f"this job: {_fmt(round(fixed, 1))} s + {marginal:.3g} s/demo"
        if marginal is not None
        else f"this job: {_fmt(round(fixed, 1))} s fixed"
    )
    entries = [(job_label, _JOB_COLOUR, "")]
    for rate, be in crossings:
        outcome = f"n*={be.demos}" if be.demos is not None else "never breaks even"
        if marginal is None:
            outcome = "n* unknown"
        entries.append((f"teleop {rate:g} s/demo: {outcome}", _TELEOP_COLOURS[rate], "6 4"))
    parts.append(
        f'<g class="legend" font-size="11" transform="translate({legend_x} {legend_y})">'
    )
    for i, (label, colour, dash) in enumerate(entries):
        dash_attr = f' stroke-dasharray="{dash}"' if dash else ""
        parts.append(
            f'<line x1="0" y1="{i * 20}" x2="22" y2="{i * 20}" stroke="{colour}" '
            f'stroke-width="2"{dash_attr}/><text x="28" y="{i * 20 + 4}">{escape(label)}</text>'
        )
    parts.append("</g></svg>")
    return "\n".join(parts) + "\n"

