"""Augmentation shards: the augment stage (`run_augment`: shard a runs trials
[a * T, (a + 1) * T), T trials per shard fixed by the job, never by the worker count, into a
directory: trials/{trial}.npz for accepted trials, report.json, params.json); the first N
accepted trials in trial order form the dataset; merging shard reports."""

from __future__ import annotations

import json
import shutil
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.core.scene import SceneDescription
from services.planner.augment.generate import Augmenter, AugmentParams, AugmentReport
from services.planner.tamp.demos import SourceDemo
from services.planner.taskspec.spec import TaskSpec

TRIALS_DIR = "trials"


def trial_name(trial: int) -> str:
    return f"{trial:07d}.npz"


@dataclass(frozen=True)
class AugmentInputs:
    """One augment shard: the scene and task spec, the source demos (every tamp shard's, in
    dataset order), which shard and how many trials each shard runs, the job's seed, and
    where its files go."""

    scene: SceneDescription
    spec: TaskSpec
    sources: Sequence[SourceDemo]
    out_dir: Path
    shard: int
    trials_per_shard: int
    seed: int

    @property
    def first_trial(self) -> int:
        return self.shard * self.trials_per_shard


@dataclass(frozen=True)
class AugmentResult:
    """What an augment shard wrote: the trials directory (accepted trials only) and the
    report (trials, accepted, acceptance rate, rejections by reason, ...) as JSON."""

    trials_dir: Path
    report: dict[str, Any]


def run_augment(
    inputs: AugmentInputs,
    params: AugmentParams | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> AugmentResult:
    """The augment stage: this shard's trials, written by run_augment_shard into
    inputs.out_dir."""
    report = run_augment_shard(
        inputs.scene,
        inputs.spec,
        inputs.sources,
        inputs.out_dir,
        seed=inputs.seed,
        first_trial=inputs.first_trial,
        trials=inputs.trials_per_shard,
        params=params,
        progress=progress,
    )
    return AugmentResult(Path(inputs.out_dir) / TRIALS_DIR, report)


def run_augment_shard(
    scene: SceneDescription,
    spec: TaskSpec,
    sources: Sequence[SourceDemo],
    out_dir: Path,
    *,
    seed: int,
    first_trial: int,
    trials: int,
    params: AugmentParams | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run trials first_trial .. first_trial + trials - 1; write accepted ones to
    out_dir/trials/ (stale files of an earlier run removed first) and out_dir/report.json.
    Returns the report (trials, accepted, acceptance rate, rejections by reason, ...)."""
    params = params or AugmentParams()
    out_dir = Path(out_dir)
    trial_dir = out_dir / TRIALS_DIR
    if trial_dir.exists():
        shutil.rmtree(trial_dir)
    trial_dir.mkdir(parents=True)
    report = AugmentReport()
    t0 = time.perf_counter()
    with Augmenter(scene, spec, sources, params=params) as aug:
        for k in range(trials):
            index = first_trial + k
            demo = aug.trial(index, seed, report)
            if demo is not None:
                demo.save(trial_dir / trial_name(index))
            if progress is not None:
                progress(report.accepted, report.trials)
    report.wall_s = time.perf_counter() - t0
    body = report.to_json() | {"first_trial": first_trial, "seed": seed}
    (out_dir / "report.json").write_text(json.dumps(body, indent=2) + "\n")
    (out_dir / "params.json").write_text(json.dumps(params.to_json(), indent=2) + "\n")
    return body


def first_accepted(paths: Sequence[Path], n: int) -> list[Path]:
    """The first n accepted trial files in trial order (file names are trial indices)."""
    return sorted(paths, key=lambda p: int(p.stem))[:n]


def merge_augment_reports(reports: Sequence[dict[str, Any]]) -> dict[str, Any]:
    trials = sum(r["trials"] for r in reports)
    accepted = sum(r["accepted"] for r in reports)
    rejections: Counter = Counter()
    stages: Counter = Counter()
    examples: dict[str, str] = {}
    phases: Counter = Counter()
    for r in reports:
        rejections.update(r["rejections_by_reason"])
        stages.update(r["rubric_stage_failures"])
        phases.update(r["phase_s"])
        for k, v in r["rejection_examples"].items():
            examples.setdefault(k, v)
    wall = sum(r["wall_s"] for r in reports)
    return {
        "shards": len(reports),
        "trials": trials,
        "accepted": accepted,
        "acceptance_rate": accepted / trials if trials else 0.0,
        "rejections_by_reason": dict(rejections.most_common()),
        "rejection_examples": examples,
        "rubric_stage_failures": dict(stages.most_common()),
        "phase_s": {k: round(v, 4) for k, v in sorted(phases.items())},
        "seconds_per_accepted_per_core": round(wall / accepted, 4) if accepted else None,
        "shard_wall_s_sum": round(wall, 3),
    }


__all__ = [
    "TRIALS_DIR",
    "AugmentInputs",
    "AugmentResult",
    "first_accepted",
    "merge_augment_reports",
    "run_augment",
    "run_augment_shard",
    "trial_name",
]
