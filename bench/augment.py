"""Augmentation benchmark: on both example tasks (xArm7), plan source demos once, then run
augmentation trials with the full plausibility filter in 1 and in 2 worker processes (the
baseline is the 1-worker run, measured in the same invocation). Reports the acceptance rate,
rejections by reason, accepted demos per second per core and the 2-vs-1 worker throughput
ratio. Targets: acceptance >= 75 %, >= 1 accepted demo/s/core on BlockIntoBowl, 2 workers
>= 1.8x one. Writes JSON; never asserts."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import UTC, datetime
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from bench._machine import machine_info

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("block_into_bowl", "fruit_packing")
PAPER_ACCEPTANCE = {"block_into_bowl": 0.330, "fruit_packing": 0.326}


def _load(task: str):
    from services.planner.taskspec.spec import build_task_spec, load_scene

    scene = load_scene(ROOT / "examples" / task / "manifest.json")
    return scene, build_task_spec(scene.instruction, scene, translator="offline")


def _shard(args) -> dict:
    task, source_dir, out, first, trials = args
    import torch

    torch.set_num_threads(1)
    from services.planner.augment.shards import run_augment_shard
    from services.planner.tamp.shards import load_demos

    scene, spec = _load(task)
    t0 = time.perf_counter()
    report = run_augment_shard(
        scene,
        spec,
        load_demos(Path(source_dir)),
        Path(out),
        seed=0,
        first_trial=first,
        trials=trials,
    )
    return report | {"process_wall_s": time.perf_counter() - t0}


def run(task: str, sources: int, trials: int, work: Path) -> dict:
    from services.cli.stages import plan_main
    from services.planner.augment.shards import merge_augment_reports

    source_dir = work / task / "sources"
    t0 = time.perf_counter()
    plan_main(ROOT / "examples" / task / "manifest.json", sources, source_dir, workers=2)
    plan_s = time.perf_counter() - t0
    rows = {}
    for workers in (1, 2):
        per = trials // workers
        jobs = [
            (task, source_dir, work / task / f"w{workers}-{k}", k * per, per)
            for k in range(workers)
        ]
        t0 = time.perf_counter()
        with ProcessPoolExecutor(max_workers=workers) as pool:
            reports = list(pool.map(_shard, jobs))
        wall = time.perf_counter() - t0
        merged = merge_augment_reports(reports)
        rows[workers] = merged | {
            "workers": workers,
            "wall_s": wall,
            "accepted_per_s": merged["accepted"] / wall,
            "accepted_per_s_per_core": merged["accepted"] / wall / workers,
        }
    one, two = rows[1], rows[2]
    return {
        "task": task,
        "source_demos": sources,
        "source_plan_s": plan_s,
        "trials": trials,
        "acceptance_rate": one["acceptance_rate"],
        "rejections_by_reason": one["rejections_by_reason"],
        "rejection_examples": one["rejection_examples"],
        "rubric_stage_failures": one["rubric_stage_failures"],
        "accepted_per_s_per_core": one["accepted_per_s_per_core"],
        "throughput_ratio_2_vs_1": two["accepted_per_s"] / one["accepted_per_s"]
        if one["accepted_per_s"]
        else None,
        "phase_s_1_worker": one["phase_s"],
        "runs": [one, two],
        "paper_acceptance": PAPER_ACCEPTANCE[task],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sources", type=int, default=10)
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--out", type=Path, default=ROOT / "build/bench/augment.json")
    args = ap.parse_args()
    machine = machine_info()
    work = args.out.parent / "augment-work"
    rows = [run(t, args.sources, args.trials, work) for t in args.tasks.split(",")]
    result = {
        "timestamp": datetime.now(UTC).isoformat(),
        "machine": {**machine, "load_average_at_end": os.getloadavg()},
        "config": vars(args) | {"out": str(args.out)},
        "tasks": rows,
        "notes": (
            "Trials run with the full plausibility filter (static objects <= 1 cm, no pre-grasp "
            "bump > 5 mm, no drag along the support, joints <= 1.05 x limits) after the rubric. "
            "The 1-worker run is the baseline for the 2-worker throughput ratio (same trials "
            "split in two shards). No images are rendered during trials."
        ),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=float) + "\n")
    print(f"{'task':<16}{'accept':>8}{'paper':>7}{'acc/s/core':>12}{'2w/1w':>7}")
    for r in rows:
        ratio = r["throughput_ratio_2_vs_1"] or 0.0
        print(
            f"{r['task']:<16}{r['acceptance_rate']:>8.0%}{r['paper_acceptance']:>7.0%}"
            f"{r['accepted_per_s_per_core']:>12.2f}{ratio:>7.2f}"
        )
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
