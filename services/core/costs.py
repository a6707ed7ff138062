"""Cost bookkeeping: human time (declared or measured) and machine time (measured per stage
shard), and the per-job summary the API reports. Seconds throughout."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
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
