"""Source-demo shards: how N demos split over K shards, the tamp stage (`run_tamp`: one
shard's demos written to a directory: demos/*.npz, report.json, params.json) and merging
shard reports."""

from __future__ import annotations

import json
import statistics
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.core.scene import SceneDescription
from services.planner.tamp.demos import (
    SourceDemo,
    TampParams,
    generate_source_demos,
    no_plan_message,
)
from services.planner.taskspec.spec import TaskSpec

DEMOS_DIR = "demos"


def shard_quota(total: int, shards: int, shard: int) -> int:
    """Demos shard `shard` of `shards` must produce so the shards sum to `total`."""
    if shards < 1 or not 0 <= shard < shards or total < 0:
        raise ValueError(f"bad shard {shard} of {shards} for {total} demos")
    return total // shards + (1 if shard < total % shards else 0)


def demo_name(shard: int, episode: int) -> str:
    """File name of a demo: sorts by shard, then episode (the dataset's order)."""
    return f"{shard:04d}_{episode:05d}.npz"


@dataclass(frozen=True)
class TampResult:
    """What a tamp shard wrote: demo paths in order and the report (as JSON)."""

    demos: tuple[Path, ...]
    report: dict[str, Any]


@dataclass(frozen=True)
class TampInputs:
    """One tamp shard: the scene and task spec (the taskspec stage's output), which shard of
    how many, the job's demo total and seed, the recording rate, and where its files go."""

    scene: SceneDescription
    spec: TaskSpec
    out_dir: Path
    shard: int
    shards: int
    total_demos: int
    seed: int
    fps: int = 20

    @property
    def quota(self) -> int:
        """Demos this shard owes (shard_quota of the total)."""
        return shard_quota(self.total_demos, self.shards, self.shard)


def run_tamp(
    inputs: TampInputs,
    params: TampParams | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> TampResult:
    """The tamp stage: this shard's quota of source demos, episode seeds from the job's seed
    and the shard index, written by run_tamp_shard into inputs.out_dir."""
    return run_tamp_shard(
        inputs.scene,
        inputs.spec,
        inputs.out_dir,
        demos=inputs.quota,
        seed=inputs.seed,
        shard=inputs.shard,
        params=params,
        fps=inputs.fps,
        progress=progress,
    )


def run_tamp_shard(
    scene: SceneDescription,
    spec: TaskSpec,
    out_dir: Path,
    *,
    demos: int,
    seed: int,
    shard: int,
    params: TampParams | None = None,
    fps: int = 20,
    progress: Callable[[int, int], None] | None = None,
) -> TampResult:
    """Generate this shard's demos into out_dir/demos/ and write out_dir/report.json and
    params.json. Stale demos of an earlier run of the same shard are removed first, so a
    rerun overwrites and never duplicates."""
    params = params or TampParams()
    out_dir = Path(out_dir)
    demo_dir = out_dir / DEMOS_DIR
    demo_dir.mkdir(parents=True, exist_ok=True)
    for stale in demo_dir.glob(f"{shard:04d}_*.npz"):
        stale.unlink()
    found, report = generate_source_demos(
        scene,
        spec,
        demos=demos,
        seed=seed,
        shard=shard,
        params=params,
        fps=fps,
        progress=progress,
    )
    paths = []
    for demo in found:
        path = demo_dir / demo_name(shard, demo.episode)
        demo.save(path)
        paths.append(path)
    body = report.to_json() | {"shard": shard, "seed": seed}
    if not found:
        body["message"] = no_plan_message(spec, report)
    (out_dir / "report.json").write_text(json.dumps(body, indent=2) + "\n")
    (out_dir / "params.json").write_text(json.dumps(params.to_json(), indent=2) + "\n")
    return TampResult(tuple(paths), body)


def merge_reports(reports: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One report over shard reports: counts and phase times summed, rates recomputed,
    segment planning median / p95 pooled from the shards' medians and p95s (worst shard)."""
    attempts = sum(r["attempts"] for r in reports)
    successes = sum(r["successes"] for r in reports)
    failures: Counter = Counter()
    examples: dict[str, str] = {}
    phases: Counter = Counter()
    retried: Counter = Counter()
    first = 0.0
    for r in reports:
        failures.update(r["failure_reasons"])
        retried.update(r.get("retried_rollouts", {}))
        first += r.get("first_rollout_success_rate", 0.0) * r["attempts"]
        for k, v in r["failure_examples"].items():
            examples.setdefault(k, v)
        phases.update(r["phase_s"])
    medians = [
        r["segment_planning_s"]["median"] for r in reports if r["segment_planning_s"]["count"]
    ]
    p95s = [r["segment_planning_s"]["p95"] for r in reports if r["segment_planning_s"]["count"]]
    wall = sum(r["wall_s"] for r in reports)
    return {
        "shards": len(reports),
        "requested": sum(r["requested"] for r in reports),
        "attempts": attempts,
        "successes": successes,
        "success_rate": successes / attempts if attempts else 0.0,
        "failure_reasons": dict(failures.most_common()),
        "failure_examples": examples,
        "retried_rollouts": dict(retried.most_common()),
        "first_rollout_success_rate": first / attempts if attempts else 0.0,
        "phase_s": {k: round(v, 4) for k, v in sorted(phases.items())},
        "planning_s_per_valid_demo": round(wall / successes, 4) if successes else None,
        "segment_planning_s": {
            "count": sum(r["segment_planning_s"]["count"] for r in reports),
            "median_of_shard_medians": statistics.median(medians) if medians else None,
            "worst_shard_p95": max(p95s) if p95s else None,
        },
        "shard_wall_s_sum": round(wall, 3),
    }


def load_demos(directory: Path) -> list[SourceDemo]:
    """Every demo under directory/demos (or directory itself), in dataset order."""
    directory = Path(directory)
    base = directory / DEMOS_DIR if (directory / DEMOS_DIR).is_dir() else directory
    return [SourceDemo.load(p) for p in sorted(base.glob("*.npz"))]


__all__ = [
    "DEMOS_DIR",
    "TampInputs",
    "TampResult",
    "demo_name",
    "load_demos",
    "merge_reports",
    "run_tamp",
    "run_tamp_shard",
    "shard_quota",
]
