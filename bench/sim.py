"""Simulation benchmark: pybullet steps/s of the xArm7 + 3 objects scene at 240 Hz (target:
>= 2400 steps/s on one core, 10x real time) against the bare robot as the in-run baseline, and
batched forward kinematics (configs/s, 1000 configurations) against a Python loop over pybullet.
Writes JSON; never asserts."""

from __future__ import annotations

import argparse
import json
import os
import time
from datetime import UTC, datetime
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pybullet as p
import torch

from bench._machine import machine_info
from services.core.scene import SceneDescription
from services.planner.sim.world import World
from services.robots import get_robot
from services.robots.kinematics import RobotKinematics

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "examples" / "fruit_packing" / "scene.json"
TARGET_STEPS_PER_S = 2400


def steps_per_second(scene: SceneDescription, steps: int, repeats: int) -> dict:
    """Steps/s with the arm under position control towards a moving target (as in planning
    rollouts) and the gripper closing; best and median of `repeats`."""
    rates = []
    with World(scene) as world:
        home = np.array(world.robot.home)
        for r in range(repeats):
            world.set_arm(home)
            t0 = time.perf_counter()
            for i in range(steps):
                if i % 24 == 0:  # a new target every 0.1 s of simulated time
                    world.command_arm(home + 0.2 * np.sin(0.01 * (i + r)))
                world.step()
            rates.append(steps / (time.perf_counter() - t0))
    return {"steps": steps, "repeats": repeats, "best": round(max(rates)),
            "median": round(float(np.median(rates))), "real_time_factor": round(
                float(np.median(rates)) / 240.0, 1)}


def fk_throughput(robot_name: str, batch: int, repeats: int, seed: int) -> dict:
    robot = get_robot(robot_name)
    kin = RobotKinematics(robot)
    rng = np.random.default_rng(seed)
    lo, hi = kin_limits(robot)
    q = rng.uniform(lo, hi, size=(batch, len(robot.arm_joints)))
    qt = torch.as_tensor(q, dtype=torch.float64)
    kin.tcp_pose(qt[:8])  # warm-up
    batched = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        kin.link_poses(qt)
        batched.append(time.perf_counter() - t0)

    client = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(robot.urdf), useFixedBase=True, physicsClientId=client)
        index = {p.getJointInfo(body, j, physicsClientId=client)[1].decode(): j
                 for j in range(p.getNumJoints(body, physicsClientId=client))}
        joints = [index[n] for n in robot.arm_joints]
        links = list(range(p.getNumJoints(body, physicsClientId=client)))
        loops = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for row in q:
                for j, v in zip(joints, row, strict=True):
                    p.resetJointState(body, j, float(v), physicsClientId=client)
                for link in links:
                    p.getLinkState(body, link, computeForwardKinematics=True,
                                   physicsClientId=client)
            loops.append(time.perf_counter() - t0)
    finally:
        p.disconnect(client)
    best_batched, best_loop = min(batched), min(loops)
    return {"robot": robot_name, "configurations": batch, "links": len(links),
            "batched_seconds": round(best_batched, 5),
            "batched_configs_per_s": round(batch / best_batched),
            "pybullet_loop_seconds": round(best_loop, 5),
            "pybullet_loop_configs_per_s": round(batch / best_loop),
            "speedup": round(best_loop / best_batched, 1)}


def kin_limits(robot) -> tuple[np.ndarray, np.ndarray]:
    client = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(robot.urdf), useFixedBase=True, physicsClientId=client)
        info = {p.getJointInfo(body, j, physicsClientId=client)[1].decode():
                p.getJointInfo(body, j, physicsClientId=client)
                for j in range(p.getNumJoints(body, physicsClientId=client))}
    finally:
        p.disconnect(client)
    lo = np.array([max(info[n][8], -np.pi) for n in robot.arm_joints])
    hi = np.array([min(info[n][9], np.pi) for n in robot.arm_joints])
    return lo, hi


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "sim.json")
    parser.add_argument("--steps", type=int, default=4800)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    if args.quick:
        args.steps, args.repeats = 480, 1
    torch.set_num_threads(1)
    machine = {**machine_info(), "torch_threads": torch.get_num_threads()}

    scene = SceneDescription.model_validate_json(SCENE.read_text())
    bare = scene.model_copy(update={"objects": []})
    full = steps_per_second(scene, args.steps, args.repeats)
    baseline = steps_per_second(bare, args.steps, args.repeats)
    result = {
        "benchmark": "sim",
        "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine,
        "stepping": {
            "scene": f"{scene.robot.name} + {len(scene.objects)} objects "
                     f"({', '.join(o.name for o in scene.objects)}), 240 Hz, one core",
            "scene_steps_per_s": full,
            "baseline_bare_robot_steps_per_s": baseline,
            "objects_cost_fraction": round(1 - full["median"] / baseline["median"], 3),
            "target_steps_per_s": TARGET_STEPS_PER_S,
            "meets_target": full["median"] >= TARGET_STEPS_PER_S,
        },
        "forward_kinematics": [fk_throughput(name, args.batch, args.repeats, seed=0)
                               for name in ("xarm7", "panda")],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    s = result["stepping"]
    print(f"stepping  {s['scene']}: {s['scene_steps_per_s']['median']} steps/s "
          f"(bare robot {s['baseline_bare_robot_steps_per_s']['median']}; target "
          f"{TARGET_STEPS_PER_S}: {'met' if s['meets_target'] else 'NOT met'})")
    for fk in result["forward_kinematics"]:
        print(f"fk        {fk['robot']}: {fk['batched_configs_per_s']} configs/s batched vs "
              f"{fk['pybullet_loop_configs_per_s']} pybullet loop ({fk['speedup']}x)")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
