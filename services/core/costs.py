"""Cost bookkeeping: human time (declared or measured) and machine time (measured per stage
shard), the per-job summary, the fixed/marginal split and the break-even against
teleoperation. Seconds throughout."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace
from datetime import datetime
from typing import Literal

from services.core.manifest import WorkspaceManifest

CostKind = Literal["human", "machine"]
CostSource = Literal["measured", "declared"]


@dataclass(frozen=True)
class CostItem:
    kind: CostKind
    category: str
    seconds: float
    source: CostSource
    worker_kind: str = ""

    def __post_init__(self) -> None:
        if self.seconds < 0:
            raise ValueError("cost seconds must be non-negative")


def human_costs_at_submission(
    manifest: WorkspaceManifest, video_duration_s: float
) -> list[CostItem]:
    """Human time known when a job is submitted. Capture defaults to the video length."""
    declared = manifest.human_time
    items = [
        CostItem("human", "capture", declared.capture_s, "declared")
        if declared.capture_s is not None
        else CostItem("human", "capture", round(video_duration_s, 3), "measured"),
    ]
    if declared.calibration_s:
        items.append(CostItem("human", "calibration", declared.calibration_s, "declared"))
    if declared.task_specification_s:
        items.append(
            CostItem("human", "task_specification", declared.task_specification_s, "declared")
        )
    return items


def machine_costs(wall_s: float, cpu_s: float, worker_kind: str) -> list[CostItem]:
    return [
        CostItem("machine", "wall", round(wall_s, 4), "measured", worker_kind),
        CostItem("machine", "cpu", round(cpu_s, 4), "measured", worker_kind),
    ]


def summarise_costs(entries: Iterable) -> dict:
    """Totals per kind and per category, from objects with kind/category/seconds/source."""
    human: dict[str, float] = {}
    machine: dict[str, float] = {}
    for e in entries:
        bucket = human if e.kind == "human" else machine
        bucket[e.category] = round(bucket.get(e.category, 0.0) + e.seconds, 4)
    return {
        "human_seconds": round(sum(human.values()), 4),
        "human_by_category": human,
        "machine_wall_seconds": machine.get("wall", 0.0),
        "machine_cpu_seconds": machine.get("cpu", 0.0),
    }


# The split of a job's machine time, as the paper's Fig. 5 charges it: everything before the
# first demonstration exists is fixed (paid once per workspace and task), the stages that turn
# accepted trials into the dataset are marginal (paid per demonstration). A stage in neither
# (a later fine-tune) is reported apart and priced in neither part.
FIXED_STAGES: tuple[str, ...] = (
    "object",
    "ingest",
    "reconstruct",
    "align",
    "decompose",
    "taskspec",
    "tamp",
)
MARGINAL_STAGES: tuple[str, ...] = ("augment", "render", "assemble", "publish")
DEFAULT_TELEOP_S_PER_DEMO = 30.0
BREAK_EVEN_FORMULA = "n* = ceil(fixed_s / (teleop_s_per_demo - marginal_s_per_demo))"

CostPart = Literal["fixed", "marginal", "other"]


def cost_part(stage: str) -> CostPart:
    if stage in FIXED_STAGES:
        return "fixed"
    if stage in MARGINAL_STAGES:
        return "marginal"
    return "other"


@dataclass(frozen=True)
class StageMachineSeconds:
    """Machine seconds one stage recorded over all its shards and attempts. `wall_s` is the
    sum of shard wall times (machine-seconds, not elapsed time); `gpu_s` is None when no
    shard of the stage recorded GPU time."""

    stage: str
    part: CostPart
    wall_s: float
    cpu_s: float
    gpu_s: float | None


def machine_seconds_by_stage(entries: Iterable) -> list[StageMachineSeconds]:
    """Per-stage machine totals from objects with kind/category/stage/seconds, in pipeline
    order (stages outside the pipeline last, by name)."""
    sums: dict[str, dict[str, float]] = {}
    for e in entries:
        if e.kind == "machine":
            by_category = sums.setdefault(e.stage, {})
            by_category[e.category] = by_category.get(e.category, 0.0) + e.seconds
    order = {stage: i for i, stage in enumerate(FIXED_STAGES + MARGINAL_STAGES)}
    return [
        StageMachineSeconds(
            stage=stage,
            part=cost_part(stage),
            wall_s=round(sums[stage].get("wall", 0.0), 4),
            cpu_s=round(sums[stage].get("cpu", 0.0), 4),
            gpu_s=round(sums[stage]["gpu"], 4) if "gpu" in sums[stage] else None,
        )
        for stage in sorted(sums, key=lambda s: (order.get(s, len(order)), s))
    ]


@dataclass(frozen=True)
class CostSplit:
    """A job's cost in the two parts generation is priced by, seconds. The fixed part counts
    human time (capture, calibration, task specification) plus the fixed stages' machine wall
    seconds, as the paper does; the marginal part is machine time only."""

    human_s: float
    fixed_machine_wall_s: float
    fixed_machine_cpu_s: float
    marginal_machine_wall_s: float
    marginal_machine_cpu_s: float
    other_machine_wall_s: float
    accepted_demos: int

    @property
    def fixed_s(self) -> float:
        return round(self.human_s + self.fixed_machine_wall_s, 4)

    @property
    def marginal_s_per_demo(self) -> float | None:
        """Marginal machine wall seconds per accepted demonstration; None with none accepted."""
        if self.accepted_demos <= 0:
            return None
        return round(self.marginal_machine_wall_s / self.accepted_demos, 6)

    @property
    def marginal_cpu_s_per_demo(self) -> float | None:
        if self.accepted_demos <= 0:
            return None
        return round(self.marginal_machine_cpu_s / self.accepted_demos, 6)


def split_costs(entries: Iterable, accepted_demos: int) -> CostSplit:
    """The fixed/marginal split of cost entries (objects with kind/category/stage/seconds)."""
    if accepted_demos < 0:
        raise ValueError("accepted_demos must be non-negative")
    entries = list(entries)
    stages = machine_seconds_by_stage(entries)

    def total(part: CostPart, field: str) -> float:
        return round(sum(getattr(s, field) for s in stages if s.part == part), 4)

    return CostSplit(
        human_s=round(sum(e.seconds for e in entries if e.kind == "human"), 4),
        fixed_machine_wall_s=total("fixed", "wall_s"),
        fixed_machine_cpu_s=total("fixed", "cpu_s"),
        marginal_machine_wall_s=total("marginal", "wall_s"),
        marginal_machine_cpu_s=total("marginal", "cpu_s"),
        other_machine_wall_s=total("other", "wall_s"),
        accepted_demos=accepted_demos,
    )


@dataclass(frozen=True)
class BreakEven:
    """The smallest number of demonstrations at which generating costs no more than
    teleoperating them (fixed_s + n * marginal <= n * teleop), or None with the reason."""

    demos: int | None
    fixed_s: float
    marginal_s_per_demo: float | None
    teleop_s_per_demo: float
    formula: str = BREAK_EVEN_FORMULA
    reason: str | None = None


def break_even(
    *, fixed_s: float, marginal_s_per_demo: float | None, teleop_s_per_demo: float
) -> BreakEven:
    """n* = ceil(fixed_s / (teleop_s_per_demo - marginal_s_per_demo)), seconds per demo.
    Generation never breaks even when its marginal cost is not below the teleoperation rate,
    and the count is unknown while no demonstration was accepted: both are data, not errors."""
    if not (teleop_s_per_demo > 0 and math.isfinite(teleop_s_per_demo)):
        raise ValueError("teleop_s_per_demo must be a finite number > 0")
    if not (fixed_s >= 0 and math.isfinite(fixed_s)):
        raise ValueError("fixed_s must be a finite number >= 0")
    result = BreakEven(None, fixed_s, marginal_s_per_demo, teleop_s_per_demo)
    if marginal_s_per_demo is None:
        return replace(
            result,
            reason="no accepted demonstrations yet: the marginal cost per demonstration is "
            "unknown",
        )
    if marginal_s_per_demo >= teleop_s_per_demo:
        return replace(
            result,
            reason=f"marginal cost {marginal_s_per_demo:g} s/demo >= teleoperation "
            f"{teleop_s_per_demo:g} s/demo: generation never breaks even",
        )
    count = fixed_s / (teleop_s_per_demo - marginal_s_per_demo)
    if not math.isfinite(count):  # a saving of 5e-324 s/demo: ceil(inf) would raise
        return replace(
            result,
            reason=f"saving {teleop_s_per_demo - marginal_s_per_demo:g} s/demo against "
            "teleoperation is too small for a finite break-even count",
        )
    return replace(result, demos=math.ceil(count))


def elapsed_span_s(intervals: Iterable[tuple[datetime | None, datetime | None]]) -> float | None:
    """Wall-clock seconds from the earliest start to the latest finish of (start, finish)
    pairs; None when there are none or any of them has not started or finished."""
    intervals = list(intervals)
    if not intervals or any(start is None or end is None for start, end in intervals):
        return None
    start = min(s for s, _ in intervals)
    end = max(e for _, e in intervals)
    return round(max(0.0, (end - start).total_seconds()), 4)
