"""Motion-planning benchmark: 50 random feasible joint-space queries (home or the previous
goal -> an IK solution for a random downward TCP pose over the table) on both example scenes
with the xArm7. Targets: median <= 75 ms, p95 <= 200 ms per segment. Writes JSON; never
asserts."""

from __future__ import annotations

import argparse
import json
import os
import time
from datetime import UTC, datetime
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from bench._machine import machine_info
from services.core.scene import SceneDescription
from services.planner.sim.world import World
from services.planner.tamp.collision import CollisionChecker
from services.planner.tamp.motion import plan_joint_path
from services.robots import get_robot

ROOT = Path(__file__).resolve().parents[1]
SCENES = ("block_into_bowl", "fruit_packing")


def random_goals(world: World, checker: CollisionChecker, n: int, rng: np.random.Generator):
    goals = []
    while len(goals) < n:
        pos = [rng.uniform(0.3, 0.6), rng.uniform(-0.35, 0.35), rng.uniform(0.03, 0.3)]
        ik = world.inverse_kinematics(pos, [0.0, 1.0, 0.0, 0.0], seed=world.robot.home)
        if ik.success and checker.is_valid(ik.joint_positions):
            goals.append(ik.joint_positions)
    return goals


def load_scene(name: str) -> SceneDescription:
    path = ROOT / "examples" / name / "scene.json"
    return SceneDescription.model_validate_json(path.read_text())


def run_scene(name: str, queries: int, seed: int) -> list[dict]:
    scene = load_scene(name)
    rng = np.random.default_rng(seed)
    with World(scene, robot=get_robot("xarm7")) as world, CollisionChecker(world) as checker:
        goals = random_goals(world, checker, queries, rng)
        start = np.asarray(world.robot.home)
        rows = []
        for k, goal in enumerate(goals):
            calls0, t0 = checker.calls, time.perf_counter()
            res = plan_joint_path(checker, start, goal, rng_seed=seed + k)
            wall = time.perf_counter() - t0
            rows.append(
                {
                    "scene": name,
                    "status": res.status,
                    "success": res.success,
                    "total_s": wall,
                    "simplify_s": res.simplify_s,
                    "checks": checker.calls - calls0,
                }
            )
            start = goal if res.success else start
    return rows


def check_rate(name: str, n: int, seed: int) -> float:
    scene = load_scene(name)
    with CollisionChecker(scene, get_robot("xarm7")) as checker:
        rng = np.random.default_rng(seed)
        home = np.asarray(checker.robot.home)
        qs = home + rng.normal(0.0, 0.5, size=(n, len(home)))
        t0 = time.perf_counter()
        for q in qs:
            checker.is_valid(q)
        return n / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--queries", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "motion.json")
    args = parser.parse_args()
    machine = machine_info()
    rows = [r for name in SCENES for r in run_scene(name, args.queries, args.seed)]
    ms = np.array([r["total_s"] for r in rows]) * 1000
    planned = [r for r in rows if r["status"] == "planned"]
    result = {
        "benchmark": "motion",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {**machine, "load_average_at_end": os.getloadavg()},
        "robot": "xarm7",
        "queries": len(rows),
        "success_rate": sum(r["success"] for r in rows) / len(rows),
        "straight_line_share": sum(r["status"] == "straight_line" for r in rows) / len(rows),
        "segment_ms": {
            "median": float(np.median(ms)),
            "p95": float(np.percentile(ms, 95)),
            "max": float(ms.max()),
        },
        "planned_only_ms": {
            "median": float(np.median([r["total_s"] for r in planned]) * 1000) if planned else None,
            "p95": float(np.percentile([r["total_s"] for r in planned], 95) * 1000)
            if planned
            else None,
        },
        "simplify_share": float(
            sum(r["simplify_s"] for r in rows) / sum(r["total_s"] for r in rows)
        ),
        "collision_checks_per_s": {
            name: round(check_rate(name, 3000, args.seed)) for name in SCENES
        },
        "targets_ms": {"median": 75, "p95": 200},
        "failures": [r for r in rows if not r["success"]],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "failures"}, indent=2))


if __name__ == "__main__":
    main()
