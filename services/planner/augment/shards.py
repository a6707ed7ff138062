"""Augmentation shards: shard a runs trials [a * T, (a + 1) * T) (T trials per shard, fixed
by the job, never by the worker count) into a directory (trials/{trial}.npz for accepted
trials, report.json); the first N accepted trials in trial order form the dataset; and
`dream augment`, which runs shards (optionally in parallel processes) until N are accepted
or the trial budget is spent."""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from services.core.scene import SceneDescription
from services.planner.augment.generate import Augmenter, AugmentParams, AugmentReport
from services.planner.tamp.demos import SourceDemo
from services.planner.taskspec.spec import TaskSpec

TRIALS_DIR = "trials"


def trial_name(trial: int) -> str:
    return f"{trial:07d}.npz"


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


def _shard_job(args: tuple) -> dict[str, Any]:
    manifest_path, source_dir, out, seed, shard, per_shard = args
    import torch

    torch.set_num_threads(1)
    from services.planner.tamp.shards import load_demos
    from services.planner.taskspec.spec import build_task_spec, load_scene

    scene = load_scene(manifest_path)
    spec = build_task_spec(scene.instruction, scene, translator="offline")
    sources = load_demos(Path(source_dir))
    report = run_augment_shard(
        scene,
        spec,
        sources,
        Path(out) / f"shard-{shard:04d}",
        seed=seed,
        first_trial=shard * per_shard,
        trials=per_shard,
    )
    return report | {"shard": shard}


def augment_main(
    source_dir: Path,
    manifest_path: Path,
    accepted: int,
    out: Path,
    *,
    seed: int | None = None,
    trials_per_shard: int = 50,
    workers: int = 1,
    max_trials: int | None = None,
) -> int:
    """`dream augment`: run shards of trials_per_shard trials (in waves of `workers`
    processes) until `accepted` trials are accepted or max_trials (default 4 x accepted)
    were run; copy the first `accepted` in trial order to out/accepted/ and write
    out/report.json. Exit 0 when enough were accepted, 1 when fewer, 2 on bad input."""
    from services.core.errors import DreamError
    from services.core.manifest import parse_manifest
    from services.planner.tamp.shards import load_demos

    try:
        manifest = parse_manifest(Path(manifest_path).read_text())
        if not load_demos(Path(source_dir)):
            raise DreamError(f"no source demos (*.npz) under {source_dir}")
    except (DreamError, OSError, ValueError) as exc:
        print(f"augment: {exc}", file=sys.stderr)
        return 2
    seed = manifest.generation.seed if seed is None else seed
    max_trials = max_trials or max(4 * accepted, trials_per_shard)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reports: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    shard = 0
    pool = (
        ProcessPoolExecutor(max_workers=min(workers, os.cpu_count() or 1)) if workers > 1 else None
    )
    try:
        while (
            sum(r["accepted"] for r in reports) < accepted and shard * trials_per_shard < max_trials
        ):
            got = sum(r["accepted"] for r in reports)
            rate = max(got / max(sum(r["trials"] for r in reports), 1), 0.05) if reports else 0.8
            wave = max(1, min(workers, math.ceil((accepted - got) / rate / trials_per_shard)))
            wave = min(wave, math.ceil((max_trials - shard * trials_per_shard) / trials_per_shard))
            jobs = [
                (manifest_path, source_dir, out, seed, s, trials_per_shard)
                for s in range(shard, shard + wave)
            ]
            results = pool.map(_shard_job, jobs) if pool else map(_shard_job, jobs)
            for r in results:
                reports.append(r)
                print(
                    f"augment: shard {r['shard']}: {r['accepted']}/{r['trials']} accepted",
                    file=sys.stderr,
                )
            shard += wave
    finally:
        if pool is not None:
            pool.shutdown()
    files = [p for s in range(shard) for p in (out / f"shard-{s:04d}" / TRIALS_DIR).glob("*.npz")]
    keep = first_accepted(files, accepted)
    dest = out / "accepted"
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir()
    for path in keep:
        shutil.copyfile(path, dest / path.name)
    merged = merge_augment_reports(reports) | {
        "requested": accepted,
        "kept": len(keep),
        "wall_s": round(time.perf_counter() - t0, 3),
        "trials_per_shard": trials_per_shard,
    }
    (out / "report.json").write_text(json.dumps(merged, indent=2) + "\n")
    print(json.dumps(merged, indent=2))
    return 0 if len(keep) >= accepted else 1


__all__ = [
    "augment_main",
    "first_accepted",
    "merge_augment_reports",
    "run_augment_shard",
    "trial_name",
]
