"""Closed-loop evaluation benchmark on block_into_bowl (xArm7, mesh-fallback splats, one
process, one thread): control steps per second per core of the evaluator with both cameras
rendered at 320x240 and at 640x480, against the same loop without rendering (the baseline,
measured in the same run: physics, rubric frames and the policy only); and the replay
policy's success rate over every episode of a freshly generated dataset. Writes JSON; never
asserts."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

from bench._machine import machine_info

ROOT = Path(__file__).resolve().parents[1]
SIZES = ((320, 240), (640, 480))


def _job():
    from services.core.manifest import parse_manifest
    from services.planner.taskspec.spec import build_task_spec
    from services.renderer.compose import fallback_scene_splats
    from services.robots import get_robot
    from services.scene.compose import compose_scene

    manifest = parse_manifest((ROOT / "examples/block_into_bowl/manifest.json").read_text())
    scene = compose_scene(manifest)
    spec = build_task_spec(manifest.instruction, scene, translator="offline")
    return manifest, scene, spec, fallback_scene_splats(scene, get_robot(scene.robot.name))


def _dataset(work: Path, demos: int, size: tuple[int, int]) -> tuple[Path, float]:
    from services.dataset import render
    from services.planner.tamp.demos import TampParams, generate_source_demos
    from services.planner.tamp.particles import ParticleParams
    from services.robots import get_robot

    manifest, scene, spec, splats = _job()
    t0 = time.perf_counter()
    fast = TampParams(particles=ParticleParams(particles=300))
    planned, _ = generate_source_demos(scene, spec, demos=demos, seed=0, params=fast)
    root = work / f"dataset-{size[0]}x{size[1]}"
    render.run_render(
        render.RenderInputs(
            splats,
            get_robot(scene.robot.name),
            manifest.cameras,
            planned,
            manifest.instruction,
            "dream/bench",
            root,
        ),
        render.RenderParams(
            *size, fps=manifest.generation.fps, action_space="joint", video_codec="h264"
        ),
    )
    return root, time.perf_counter() - t0


def _twin(root: Path, *, size: tuple[int, int] | None = None):
    from services.training.evaluate import Twin

    manifest, scene, spec, splats = _job()
    features, fps = Twin.read_features(root)
    if size is not None:  # the same episodes observed at another resolution
        for key in ("observation.images.front", "observation.images.wrist"):
            features[key] = {**features[key], "shape": [size[1], size[0], 3]}
    return Twin(scene, spec.rubric, splats, manifest.cameras, features, fps, manifest.instruction)


class _Blind:
    """The loop without rendering: the baseline of the control-step rate."""

    def __init__(self, loop):
        self.loop = loop

    def observe(self, world):
        import torch

        from services.planner.taskspec.recording import gripper_opening

        q = world.get_arm()
        return {
            "observation.state": torch.tensor([[*q, gripper_opening(world)]], dtype=torch.float32)
        }


def _steps_per_s(root: Path, size: tuple[int, int] | None, steps: int) -> dict:
    from services.training.evaluate import ClosedLoop
    from services.training.replay import ReplayPolicy, read_recorded_episodes

    episode = read_recorded_episodes(root, [0])[0]
    loop = ClosedLoop(_twin(root, size=size or SIZES[0]))
    if size is None:
        loop.observe = _Blind(loop).observe
    loop.rollout(ReplayPolicy(episode), episode.layout, max_steps=2)  # JIT and caches warm
    t0, c0 = time.perf_counter(), time.process_time()
    loop.rollout(ReplayPolicy(episode), episode.layout, max_steps=steps)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "size": None if size is None else f"{size[0]}x{size[1]}",
        "steps": steps,
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "control_steps_per_s_per_core": round(steps / cpu, 3),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--demos", type=int, default=3, help="episodes of the replayed dataset")
    ap.add_argument("--steps", type=int, default=40, help="control steps per speed run")
    ap.add_argument("--out", type=Path, default=ROOT / "build/bench/evaluate.json")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from services.training.replay import replay_gate

    machine = machine_info()
    work = args.out.parent / "evaluate-work"
    root, dataset_s = _dataset(work, args.demos, SIZES[0])
    speed = [_steps_per_s(root, None, args.steps)]
    speed += [_steps_per_s(root, size, args.steps) for size in SIZES]
    gate = replay_gate(_twin(root), root, sample=args.demos)
    result = {
        "timestamp": datetime.now(UTC).isoformat(),
        "machine": {**machine, "load_average_at_end": os.getloadavg()},
        "config": vars(args) | {"out": str(args.out)},
        "dataset": {"episodes": args.demos, "size": "320x240", "plan_and_render_s": dataset_s},
        "control_steps": speed,
        "replay": gate.to_json()
        | {"control_steps_per_s": gate.report.to_json()["control_steps_per_s"]},
        "notes": (
            "One control step: both cameras rendered from the mesh-fallback splats (numba, one "
            "thread) at the size given, the observation in the dataset's format, the replay "
            "policy's action, 12 physics steps at 240 Hz and a rubric frame. size null: the "
            "same loop without rendering (baseline). CPU seconds of this process."
        ),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=float) + "\n")
    print(f"{'cameras':<12}{'steps/s/core':>14}")
    for row in speed:
        print(f"{row['size'] or 'none':<12}{row['control_steps_per_s_per_core']:>14.2f}")
    print(
        f"replay success {gate.value:.2f} over {len(gate.episodes)} episodes "
        f"(drift max {max(gate.drift_rad.values()):.4f} rad)"
    )
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
