"""Marginal cost per generated demonstration and the break-even against teleoperation.

For both examples (xArm7) at 320x240 and 640x480: machine seconds (CPU seconds, one core:
numba and torch on 1 thread) per accepted demonstration by part -- augment trial, frame
composition, rasterisation per camera (front, wrist), video encoding, dataset writing,
assemble -- measured on the render stage's own code path (`services.dataset.render.run_render`
over accepted augmentation trials, then `merge_shard_datasets`), and the wall-clock break-even
n* = ceil(fixed / (teleop - marginal / workers)) against 12 / 30 / 60 s per teleoperated demo
for 1 and 2 workers. The fixed part is the 30 s capture + reconstruction + 50 TAMP source demos
(bench/reconstruction.py's and bench/tamp.py's JSON when present, else their README rows).

Each example renders the splats reconstructed from its embedded run's capture
(`_marginal_cache.RUN_STORES`: make demo's BlockIntoBowl run; a FruitPacking run made as
README "Benchmarks" says): with `--background default` the `default` preset rebuilt from that
capture (reconstruct -> align -> decompose, built once and cached under build/bench/cache),
with `demo-run` the run's own decomposition; an example without a run, or `--background
mesh`, renders mesh-fallback splats (the JSON says which). Writes JSON; never asserts."""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench._machine import machine_info  # noqa: E402

TASKS = ("block_into_bowl", "fruit_packing")
SIZES = ((320, 240), (640, 480))
TELEOP_S = (12, 30, 60)
WORKERS = (1, 2)
CAPTURE_S = 30.0
# README "Benchmarks" rows (measured here) used when the benches' JSON is absent.
README_FIXED = {
    "reconstruction_s": 375.0,  # bench/reconstruction.py: ingest, SfM, 2 x align, splat, decompose
    "tamp_s_2_workers": {"block_into_bowl": 41.6, "fruit_packing": 127.7},  # bench/tamp.py
}
PAPER_BREAK_EVEN = {"block_into_bowl": 73, "fruit_packing": 168}


def fixed_costs(task: str) -> dict:
    """Fixed wall seconds before the first demonstration: capture + reconstruction + TAMP
    (50 source demos). TAMP was measured with 2 workers; one worker is taken as twice that."""
    out = {"capture_s": CAPTURE_S, "source": {}}
    rec = ROOT / "build" / "bench" / "reconstruction.json"
    if rec.exists() and "fixed_cost_s" in json.loads(rec.read_text()):
        out["reconstruction_s"] = json.loads(rec.read_text())["fixed_cost_s"]["total"]
        out["source"]["reconstruction"] = str(rec.relative_to(ROOT))
    else:
        out["reconstruction_s"] = README_FIXED["reconstruction_s"]
        out["source"]["reconstruction"] = "README Benchmarks row (bench/reconstruction.py)"
    tamp = ROOT / "build" / "bench" / "tamp.json"
    t2 = None
    if tamp.exists():
        for row in json.loads(tamp.read_text()).get("tasks", []):
            if row.get("task") == task and row.get("wall_s"):
                t2 = float(row["wall_s"])
                out["source"]["tamp"] = str(tamp.relative_to(ROOT))
    if t2 is None:
        t2 = README_FIXED["tamp_s_2_workers"][task]
        out["source"]["tamp"] = "README Benchmarks row (bench/tamp.py, 2 workers)"
    out["tamp_s"] = {"1": 2 * t2, "2": t2}
    out["total_s"] = {
        w: out["capture_s"] + out["reconstruction_s"] + out["tamp_s"][w] for w in ("1", "2")
    }
    return out


def break_even(fixed: dict, marginal_s: float) -> dict:
    """{teleop_s: {workers: n* or None}}: None where a generated demo (marginal / workers of
    wall) costs no less than a teleoperated one."""
    out: dict = {}
    for t in TELEOP_S:
        out[str(t)] = {}
        for w in WORKERS:
            per = marginal_s / w
            out[str(t)][str(w)] = (
                None if per >= t else math.ceil(fixed["total_s"][str(w)] / (t - per))
            )
    return out


# lerobot's save_episode / finalize: paid once per episode however many of its frames were
# rendered, so not scaled by the frame stride (folded into dataset_writing afterwards).
EPISODE_WRITING = "episode_writing"


class Clock:
    """CPU seconds by part on the calling thread (thread_time), nested calls not counted
    twice (the innermost part keeps its time, the outer one loses it)."""

    def __init__(self) -> None:
        self.parts: dict[str, float] = {}
        self.stack: list[list] = []

    @contextmanager
    def part(self, name: str):
        t0 = time.thread_time()
        self.stack.append([name, 0.0])
        try:
            yield
        finally:
            _, inner = self.stack.pop()
            spent = time.thread_time() - t0
            self.parts[name] = self.parts.get(name, 0.0) + spent - inner
            if self.stack:
                self.stack[-1][1] += spent


@contextmanager
def instrument(clock: Clock, encoder_cpu: list):
    """Time the render stage's parts on its real code path: rasterisation per camera (the
    numba backend's rasterize, front vs wrist by the camera's pose), frame composition
    (FrameComposer's rendering methods, less rasterisation), and the CPU of lerobot's
    per-camera encoder threads."""
    from lerobot.datasets import video_utils
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from services.renderer import _numba_raster
    from services.renderer import compose as comp

    saved = []

    def patch(obj, name, wrapper):
        if hasattr(obj, name):
            saved.append((obj, name, getattr(obj, name)))
            setattr(obj, name, wrapper(getattr(obj, name)))

    def raster(fn):
        def wrapped(g, camera, *a, **k):
            front = getattr(threading.current_thread(), "_front_camera", None)
            is_front = front is not None and (camera.world_from_camera == front).all()
            with clock.part("rasterise_front" if is_front else "rasterise_wrist"):
                return fn(g, camera, *a, **k)

        return wrapped

    def composing(fn):
        def wrapped(self, *a, **k):
            threading.current_thread()._front_camera = self.front.world_from_camera
            with clock.part("compose"):
                return fn(self, *a, **k)

        return wrapped

    def encoder_run(fn):
        def wrapped(self, *a, **k):
            try:
                return fn(self, *a, **k)
            finally:
                encoder_cpu.append(time.thread_time())

        return wrapped

    patch(_numba_raster, "rasterize", raster)
    for name in ("render_frame", "render_frames", "render_episode"):
        patch(comp.FrameComposer, name, composing)
    patch(video_utils._CameraEncoderThread, "run", encoder_run)

    def per_episode(fn):
        def wrapped(self, *a, **k):
            with clock.part(EPISODE_WRITING):
                return fn(self, *a, **k)

        return wrapped

    for name in ("save_episode", "finalize"):
        patch(LeRobotDataset, name, per_episode)
    try:
        yield
    finally:
        for obj, name, fn in reversed(saved):
            setattr(obj, name, fn)


def make_trials(task: str, sources: int, trials: int, work: Path) -> dict:
    """Plan `sources` source demos, then run `trials` augmentation trials in this process
    (one thread): the accepted trials (paths) and the CPU seconds per accepted trial."""
    import torch

    torch.set_num_threads(1)
    from services.cli.stages import plan_main
    from services.planner.augment.shards import run_augment_shard
    from services.planner.tamp.shards import load_demos
    from services.planner.taskspec.spec import build_task_spec, load_scene

    manifest = ROOT / "examples" / task / "manifest.json"
    src = work / task / "sources"
    if not list((src / "demos").glob("*.npz")):
        plan_main(manifest, sources, src, workers=1)
    scene = load_scene(manifest)
    spec = build_task_spec(scene.instruction, scene, translator="offline")
    c0 = time.process_time()
    report = run_augment_shard(
        scene, spec, load_demos(src / "demos"), work / task / "augment", seed=0,
        first_trial=0, trials=trials,
    )  # fmt: skip
    cpu = time.process_time() - c0
    paths = sorted((work / task / "augment" / "trials").glob("*.npz"))
    return {
        "paths": paths,
        "trials": report["trials"],
        "accepted": report["accepted"],
        "cpu_s_per_accepted": cpu / max(report["accepted"], 1),
    }


def reconstruction_for(task: str, background: str) -> dict | None:
    """Where `task`'s reconstructed splats come from: its embedded run's capture
    (`_marginal_cache.RUN_STORES`), as that run decomposed it (`demo-run`) or rebuilt with
    the `default` preset (cached); None (mesh fallback) for `mesh` or without a run."""
    from bench import _marginal_cache

    store = _marginal_cache.RUN_STORES.get(task)
    got = None if background == "mesh" or store is None else (
        _marginal_cache.demo_capture_inputs(store)
    )
    if got is None:
        return None
    if background == "default":
        path, built = _marginal_cache.build_decomposition(*got, preset="default")
        return built | {"path": str(path), "manifest": str(got[1])}
    job = got[1].parents[2]
    manifest = json.loads(got[1].read_text())
    return {
        "preset": manifest["generation"]["splat_preset"],
        "source": f"the embedded run's own decompose stage output ({store.parent})",
        "path": str(job / "decompose" / "0"),
        "manifest": str(got[1]),
    }


def scene_splats(task: str, cache_report: dict | None):
    from services.core.manifest import parse_manifest
    from services.robots import get_robot
    from services.scene.compose import compose_scene

    manifest = parse_manifest((ROOT / "examples" / task / "manifest.json").read_text())
    robot = get_robot("xarm7")
    if cache_report is not None:
        from services.reconstruction.decompose import load_decomposition

        ingested = parse_manifest(Path(cache_report["manifest"]).read_text())
        return load_decomposition(cache_report["path"]), robot, ingested.cameras, "reconstruction"
    from services.renderer.compose import fallback_scene_splats

    splats = fallback_scene_splats(compose_scene(manifest), robot)
    return splats, robot, manifest.cameras, "mesh fallback"


class Strided:
    """Every `stride`-th frame of a recorded episode (a RenderableEpisode): the per-frame
    costs are measured on these and scaled to the whole episode."""

    def __init__(self, demo, stride: int) -> None:
        self.episode, self.seed, self.initial_poses = demo.episode, demo.seed, demo.initial_poses
        self.object_names = demo.object_names
        for name in ("arm_q", "arm_target", "gripper_command", "gripper_opening", "ee_pose",
                     "object_poses"):  # fmt: skip
            setattr(self, name, getattr(demo, name)[::stride])

    def __len__(self) -> int:
        return len(self.arm_q)


@contextmanager
def float64_blend():
    """The render stage as it was before the float32 images-only blend (the in-run
    baseline): its FrameComposer built with images_only=False."""
    from services.dataset import render

    saved = render.FrameComposer

    def composer(*args, **kwargs):
        return saved(*args, **(kwargs | {"images_only": False}))

    render.FrameComposer = composer
    try:
        yield
    finally:
        render.FrameComposer = saved


def measure_render(task, splats, robot, cameras, trial_paths, size, codec, work, stride=1):
    """Render + write the accepted trials (every stride-th frame) as one shard through
    run_render, then assemble (merge) it: CPU seconds per demo by part, per-frame parts
    scaled to the episodes' full length."""
    from services.dataset import render
    from services.dataset.assemble import merge_shard_datasets
    from services.planner.tamp.demos import SourceDemo

    full = [SourceDemo.load(p) for p in trial_paths]
    demos = [Strided(d, stride) if stride > 1 else d for d in full]
    frames = sum(len(d) for d in full)
    scale = frames / sum(len(d) for d in demos)
    out = work / f"{task}-{size[0]}x{size[1]}"
    shutil.rmtree(out, ignore_errors=True)
    inputs = render.RenderInputs(
        splats=splats, robot=robot, cameras=cameras, episodes=demos, instruction="bench",
        repo_id="bench/marginal", out_dir=out / "shard",
    )  # fmt: skip
    params = render.RenderParams(size[0], size[1], 20, "joint", codec)
    clock, encoder_cpu = Clock(), []
    with instrument(clock, encoder_cpu):
        c0, w0, t0 = time.process_time(), time.perf_counter(), time.thread_time()
        with clock.part("dataset_writing"):
            render.run_render(inputs, params)
        total_cpu = time.process_time() - c0
        wall = time.perf_counter() - w0
        main_cpu = time.thread_time() - t0
    encode_cpu = sum(encoder_cpu) if encoder_cpu else 0.0
    c0 = time.process_time()
    merge_shard_datasets([out / "shard"], "bench/marginal", out / "assembled")
    assemble_cpu = time.process_time() - c0
    n = len(demos)
    per_episode = clock.parts.pop(EPISODE_WRITING, 0.0) / n
    parts = {k: scale * v / n for k, v in clock.parts.items()}
    parts["dataset_writing"] = parts.get("dataset_writing", 0.0) + per_episode
    # dataset_writing so far = the main thread's time outside composition/rasterisation;
    # CPU on other threads that is not the encoders' (lerobot's writers) goes there too.
    other_threads = total_cpu - main_cpu - encode_cpu
    parts["dataset_writing"] += scale * max(other_threads, 0.0) / n
    parts["video_encoding"] = scale * encode_cpu / n
    parts["assemble"] = scale * assemble_cpu / n
    shutil.rmtree(out, ignore_errors=True)
    return {
        "episodes": n,
        "frames": frames,
        "frames_per_demo": frames / n,
        "frame_stride": stride,
        # the per-episode writing counted once, the rest scaled to every frame
        "render_stage_cpu_s_per_demo": scale * (total_cpu / n - per_episode) + per_episode,
        "render_stage_wall_s_per_demo": scale * wall / n,
        "episode_writing_s_per_demo": per_episode,
        "parts_s": parts,
    }


def gpu_section() -> dict:
    """The gsplat render stage is measured only where a CUDA device and gsplat are present;
    elsewhere the entry says why it was skipped."""
    import torch

    if not torch.cuda.is_available():
        return {"skipped": "no CUDA device on this machine (no GPU lent to this run)"}
    from services.renderer._gsplat_raster import gsplat_available

    if not gsplat_available():
        return {"skipped": "gsplat is not installed"}
    return {"skipped": "not measured: the CPU marginal cost is this bench's subject"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "marginal.json")
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--sources", type=int, default=2, help="source demos per task")
    parser.add_argument("--trials", type=int, default=4, help="augmentation trials per task")
    parser.add_argument("--episodes", type=int, default=2, help="accepted demos rendered")
    parser.add_argument("--codec", default="h264")
    parser.add_argument("--sizes", default="320x240,640x480")
    parser.add_argument("--stride", type=int, default=1, help="render every k-th frame")
    parser.add_argument(
        "--baseline-float64",
        action="store_true",
        help="also measure each size with the float64 blend (the render stage before the "
        "images-only blend), back to back, as the in-run baseline",
    )
    parser.add_argument(
        "--trials-dir",
        type=Path,
        default=ROOT / "build" / "bench" / "cache" / "marginal-trials",
        help="source demos (planned once, reused) and augmentation trials per task",
    )
    parser.add_argument(
        "--background",
        choices=("default", "demo-run", "mesh"),
        default="default",
        help="BlockIntoBowl's splats: the `default` preset built from the demo run's capture "
        "(cached), the demo run's own decomposition (its manifest's preset), or meshes",
    )
    args = parser.parse_args()
    import numba
    import torch

    numba.set_num_threads(1)
    torch.set_num_threads(1)

    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    report: dict = {
        "timestamp": datetime.now(UTC).isoformat(),
        "machine": machine_info() | {"numba_threads": 1, "torch_threads": 1},
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
    }
    backgrounds = {
        task: reconstruction_for(task, args.background) for task in args.tasks.split(",")
    }
    report["reconstructed_background"] = {
        task: b or "none: no run of this example's capture (mesh-fallback splats)"
        for task, b in backgrounds.items()
    }
    work = Path(tempfile.mkdtemp(prefix="bench-marginal-"))
    trials_dir = args.trials_dir
    try:
        for task in args.tasks.split(","):
            t = make_trials(task, args.sources, args.trials, trials_dir)
            splats, robot, cameras, source = scene_splats(task, backgrounds[task])
            row: dict = {
                "splats": source,
                "gaussians": {
                    "background": len(splats.background.means),
                    "robot": len(splats.rig),
                    "objects": sum(len(g.means) for g in splats.objects.values()),
                },
                "augment": {k: v for k, v in t.items() if k != "paths"},
                "fixed": fixed_costs(task),
                "paper_break_even_demos": PAPER_BREAK_EVEN[task],
            }
            paths = t["paths"][: args.episodes]
            # warm-up: numba cache load and lerobot / codec initialisation
            measure_render(task, splats, robot, cameras, paths[:1], (64, 48), args.codec, work, 20)
            for size in sizes:
                m = measure_render(
                    task, splats, robot, cameras, paths, size, args.codec, work, args.stride
                )
                parts = {"augment_trial": t["cpu_s_per_accepted"], **m.pop("parts_s")}
                marginal = sum(parts.values())
                row[f"{size[0]}x{size[1]}"] = {
                    "marginal_s_per_demo": marginal,
                    "parts_s": parts,
                    "fixed_s": row["fixed"]["total_s"]["2"],
                    "break_even_demos": break_even(row["fixed"], marginal),
                    **m,
                }
                if args.baseline_float64:
                    with float64_blend():
                        b = measure_render(
                            task, splats, robot, cameras, paths, size, args.codec, work,
                            args.stride,
                        )  # fmt: skip
                    b_parts = {"augment_trial": t["cpu_s_per_accepted"], **b.pop("parts_s")}
                    row[f"{size[0]}x{size[1]}"]["baseline_float64_blend"] = {
                        "marginal_s_per_demo": sum(b_parts.values()),
                        "parts_s": b_parts,
                        "break_even_demos": break_even(row["fixed"], sum(b_parts.values())),
                        **b,
                    }
                print(task, size, json.dumps(row[f"{size[0]}x{size[1]}"], default=float))
            report[task] = row
            args.out.parent.mkdir(parents=True, exist_ok=True)  # each task as it completes
            args.out.write_text(json.dumps(report, indent=2, default=float) + "\n")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    report["gpu"] = gpu_section()
    report["machine"]["load_average_at_end"] = os.getloadavg()
    report["notes"] = [
        "Machine seconds = CPU seconds of this process (all threads), numba and torch on one "
        "thread: the cost on one core, robust to other processes on a shared machine.",
        "augment_trial: CPU of run_augment_shard per accepted trial (sources planned first).",
        "compose: FrameComposer's per-frame work less rasterisation; rasterise_*: the numba "
        "rasterizer per camera; video_encoding: lerobot's per-camera encoder threads' CPU; "
        "dataset_writing: the rest of run_render (lerobot's add_frame/save_episode/finalize, "
        "state rows, metadata; with --stride k the per-frame parts are scaled by k, "
        "save_episode/finalize are not: paid once per episode, episode_writing_s_per_demo); "
        "assemble: merge_shard_datasets per demo (no replay gate).",
        "Break-even: n* = ceil(fixed / (teleop - marginal / workers)); fixed = 30 s capture + "
        "reconstruction + 50 TAMP source demos (TAMP measured with 2 workers, 1 worker = 2x).",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=float) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
