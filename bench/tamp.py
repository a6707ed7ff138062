"""TAMP source-demo benchmark: `dream plan` on both example tasks (xArm7), 50 demos each by
default, in shards over worker processes; baseline in the same run: the scripted top-down
pick-and-place (five planned/straight segments, no particles) executed the same way.
Targets (2-core CPU): 50 BlockIntoBowl demos <= 60 s, 50 FruitPacking <= 180 s, success
>= 95 %, segment planning median <= 75 ms and p95 <= 200 ms. Writes JSON; never asserts."""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from bench._machine import machine_info

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("block_into_bowl", "fruit_packing")
PAPER = {  # DREAM paper, GPU, 50 source demos: minutes and planner success
    "block_into_bowl": {"minutes": 25.8, "success_rate": 1.00},
    "fruit_packing": {"minutes": 84.6, "success_rate": 0.62},
}
TARGET_S = {"block_into_bowl": 60.0, "fruit_packing": 180.0}


def scripted_baseline(runs: int) -> dict:
    """Wall time of the scripted pick-and-place (plan_pick_and_place + execute) on
    BlockIntoBowl, the fixed cost the particle stage adds to."""
    import torch

    torch.set_num_threads(1)
    from services.core.manifest import parse_manifest
    from services.planner.sim.world import World
    from services.planner.tamp.collision import CollisionChecker
    from services.planner.tamp.execute import PlanFailure, execute_segments, plan_pick_and_place
    from services.scene.compose import compose_scene

    manifest = parse_manifest((ROOT / "examples/block_into_bowl/manifest.json").read_text())
    scene = compose_scene(manifest)
    times, ok = [], 0
    with World(scene) as world:
        start = world.get_state()
        for k in range(runs):
            world.set_state(start)
            world.step(60)
            t0 = time.perf_counter()
            with CollisionChecker(world) as checker:
                bowl, _ = world.object_pose("red_bowl")
                plan = plan_pick_and_place(
                    world, checker, "blue_block", bowl, grasp_dz=0.005, rng_seed=k
                )
            if not isinstance(plan, PlanFailure):
                ok += execute_segments(world, plan).success
            times.append(time.perf_counter() - t0)
    return {
        "runs": runs,
        "succeeded": ok,
        "median_s_per_demo": statistics.median(times),
        "note": "top-down grasp at the block's centre, no particles, no randomisation",
    }


def run_task(task: str, demos: int, workers: int, out: Path) -> dict:
    from services.cli.stages import plan_main

    t0 = time.perf_counter()
    code = plan_main(ROOT / "examples" / task / "manifest.json", demos, out / task, workers=workers)
    wall = time.perf_counter() - t0
    report = json.loads((out / task / "report.json").read_text())
    seg = report["segment_planning_s"]
    return {
        "task": task,
        "exit_code": code,
        "demos": report["successes"],
        "requested": demos,
        "attempts": report["attempts"],
        "success_rate": report["success_rate"],
        "wall_s": wall,
        "wall_s_per_valid_demo": wall / max(report["successes"], 1),
        "cpu_s_per_valid_demo": report["planning_s_per_valid_demo"],
        "phase_s": report["phase_s"],
        "failure_reasons": report["failure_reasons"],
        "failure_examples": report["failure_examples"],
        "first_rollout_success_rate": report.get("first_rollout_success_rate"),
        "retried_rollouts": report.get("retried_rollouts", {}),
        "segment_planning_median_s": seg["median_of_shard_medians"],
        "segment_planning_p95_s": seg["worst_shard_p95"],
        "target_wall_s": TARGET_S[task] * demos / 50,
        "paper": PAPER[task],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--demos", type=int, default=50)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--baseline-runs", type=int, default=10)
    ap.add_argument("--out", type=Path, default=ROOT / "build/bench/tamp.json")
    args = ap.parse_args()
    machine = machine_info()
    work = args.out.parent / "tamp-demos"
    baseline = scripted_baseline(args.baseline_runs)
    rows = [run_task(t, args.demos, args.workers, work) for t in args.tasks.split(",")]
    result = {
        "timestamp": datetime.now(UTC).isoformat(),
        "machine": {**machine, "load_average_at_end": os.getloadavg()},
        "config": vars(args) | {"out": str(args.out)},
        "baseline_scripted_pick_place": baseline,
        "tasks": rows,
        "notes": (
            "wall_s is the whole `dream plan` run (shards over worker processes, one torch "
            "thread each); cpu_s_per_valid_demo sums the shards' wall times. Segment planning: "
            "OMPL RRTConnect + simplification per planned segment (median of shard medians, "
            "worst shard p95). No images are rendered while planning."
        ),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=float) + "\n")
    print(f"baseline scripted pick-and-place: {baseline['median_s_per_demo']:.2f} s/demo")
    print(
        f"{'task':<16}{'demos':>7}{'success':>9}{'wall s':>9}{'target':>8}{'seg p50':>9}{'p95':>7}"
    )
    for r in rows:
        print(
            f"{r['task']:<16}{r['demos']:>7}{r['success_rate']:>9.0%}{r['wall_s']:>9.1f}"
            f"{r['target_wall_s']:>8.0f}{r['segment_planning_median_s'] * 1e3:>8.0f}m"
            f"{r['segment_planning_p95_s'] * 1e3:>6.0f}m"
        )
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
