"""Source-demo shards: how N demos split over K shards, one shard's run written to a
directory (demos/*.npz, report.json, params.json), merging shard reports, and `dream plan`
(all shards of a manifest, optionally in parallel processes)."""

from __future__ import annotations

import json
import math
import os
import shutil
import statistics
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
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
class ShardResult:
    """What run_tamp_shard wrote: demo paths in order and the report (as JSON)."""

    demos: tuple[Path, ...]
    report: dict[str, Any]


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
) -> ShardResult:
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
    return ShardResult(tuple(paths), body)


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


def _shard_worker(args: tuple) -> dict[str, Any]:
    manifest_path, out, demos, seed, shard, fps = args
    import torch

    torch.set_num_threads(1)  # one process per core
    scene, spec = _load(manifest_path)
    result = run_tamp_shard(
        scene,
        spec,
        Path(out) / f"shard-{shard:04d}",
        demos=demos,
        seed=seed,
        shard=shard,
        fps=fps,
    )
    return result.report


def _load(manifest_path: Path) -> tuple[SceneDescription, TaskSpec]:
    from services.planner.taskspec.spec import build_task_spec, load_scene

    scene = load_scene(manifest_path)
    return scene, build_task_spec(scene.instruction, scene, translator="offline")


def plan_main(
    manifest_path: Path,
    demos: int,
    out: Path,
    *,
    seed: int | None = None,
    shards: int | None = None,
    workers: int = 1,
) -> int:
    """`dream plan`: demos for the manifest's task (offline translator) into out/demos/
    (all shards' files) and out/report.json (merged) with each shard's files under
    out/shard-K/. Returns 0 when every requested demo was produced, 1 when some were
    (the report says why the rest failed), 2 when none or the input is bad."""
    from services.core.errors import DreamError
    from services.core.manifest import parse_manifest

    try:
        manifest = parse_manifest(Path(manifest_path).read_text())
    except (DreamError, OSError) as exc:
        print(f"plan: {exc}", file=sys.stderr)
        return 2
    seed = manifest.generation.seed if seed is None else seed
    fps = manifest.generation.fps
    shards = shards or max(1, math.ceil(demos / 10))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        (manifest_path, out, shard_quota(demos, shards, k), seed, k, fps) for k in range(shards)
    ]
    t0 = time.perf_counter()
    print(f"plan: {demos} demos in {shards} shard(s), {workers} worker(s)", file=sys.stderr)
    try:
        if workers > 1:
            with ProcessPoolExecutor(max_workers=min(workers, os.cpu_count() or 1)) as pool:
                reports = []
                for report in pool.map(_shard_worker, jobs):
                    reports.append(report)
                    print(
                        f"plan: shard {report['shard']}: {report['successes']}/"
                        f"{report['requested']} demos, {report['attempts']} episodes",
                        file=sys.stderr,
                    )
        else:
            reports = []
            for job in jobs:
                reports.append(_shard_worker(job))
                r = reports[-1]
                print(
                    f"plan: shard {r['shard']}: {r['successes']}/{r['requested']} demos, "
                    f"{r['attempts']} episodes",
                    file=sys.stderr,
                )
    except DreamError as exc:
        print(f"plan: {exc}", file=sys.stderr)
        return 2
    demo_dir = out / DEMOS_DIR
    demo_dir.mkdir(exist_ok=True)
    for stale in demo_dir.glob("*.npz"):
        stale.unlink()
    for k in range(shards):
        for path in sorted((out / f"shard-{k:04d}" / DEMOS_DIR).glob("*.npz")):
            shutil.copyfile(path, demo_dir / path.name)
    merged = merge_reports(reports) | {"wall_s": round(time.perf_counter() - t0, 3)}
    (out / "report.json").write_text(json.dumps(merged, indent=2) + "\n")
    print(json.dumps(merged, indent=2))
    produced = merged["successes"]
    if produced == 0:
        message = next((r.get("message") for r in reports if r.get("message")), "")
        print(f"plan: {message}", file=sys.stderr)
        return 2
    return 0 if produced >= demos else 1


__all__ = [
    "ShardResult",
    "load_demos",
    "merge_reports",
    "plan_main",
    "run_tamp_shard",
    "shard_quota",
]
