"""Rasteriser benchmark: forward frames/s at 640x480 for 50k / 200k / 500k Gaussians (numba
CPU backend on 1 thread and on all threads, the torch reference as the baseline in the same
run), and training-iteration time (forward + backward) at 320x240 with 50k Gaussians, numba's
hand-written backward vs autograd through the reference. Prints a table, writes JSON; never
asserts."""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from datetime import UTC, datetime
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # keep torch's intra-op pool out of the way

import numba
import numpy as np
import torch

from bench._machine import machine_info
from services.renderer import Camera, GaussianSet, render
from services.renderer.random_scene import random_gaussians_in_view

ROOT = Path(__file__).resolve().parents[1]

SCENE = {  # a random splat-like scene in front of the camera
    "depth_range_m": (1.0, 4.0),
    "scale_range_m": (0.004, 0.04),
    "opacity_range": (0.45, 0.99),
    "sh_degree": 3,
}
BACKGROUND = (0.0, 0.0, 0.0)


def bench_camera(width: int, height: int) -> Camera:
    """640x480 camera with a 62 degree horizontal field of view (fx = 525 px), resized."""
    cam = Camera.look_at((0, 0, 0), (0, 0, 1), up=(0, -1, 0), width=640, height=480, fx=525.0)
    return cam if (width, height) == (640, 480) else cam.scaled(width, height)


def make_scene(count: int, seed: int) -> GaussianSet:
    return random_gaussians_in_view(
        bench_camera(640, 480), count, np.random.default_rng(seed), **SCENE
    )


def pin_torch_to_one_thread() -> None:
    """numba's OpenMP layer and torch share one OpenMP runtime, so numba.set_num_threads
    also changes torch's pool; the baseline is measured on one thread, like threads_1."""
    torch.set_num_threads(1)


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    mse = float(((a.double() - b.double()) ** 2).mean())
    return math.inf if mse == 0 else 10.0 * math.log10(1.0 / mse)


def timed(fn, reps: int) -> dict:
    """Run fn `reps` times: best / median wall seconds and CPU seconds of this process."""
    walls, cpus, out = [], [], None
    for _ in range(reps):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return {
        "best_s": min(walls),
        "median_s": statistics.median(walls),
        "cpu_s_median": statistics.median(cpus),
        "reps": reps,
        "last": out,
    }


def stats_of(out) -> dict:
    return {
        "visible_gaussians": out.stats.visible,
        "tile_pairs": out.stats.tile_pairs,
        "blended_per_pixel": round(out.stats.blended_per_pixel, 2),
    }


def forward_section(counts: list[int], torch_counts: set[int], seed: int, reps: int) -> list:
    cam = bench_camera(640, 480)
    rows = []
    for count in counts:
        g = make_scene(count, seed)
        t0 = time.perf_counter()
        render(g, cam, backend="numba", background=BACKGROUND)  # compile / cache load
        first_call_s = time.perf_counter() - t0
        row = {"gaussians": count, "width": 640, "height": 480, "numba": {}}
        row["numba_first_call_s"] = round(first_call_s, 3)
        for threads in sorted({1, numba.config.NUMBA_NUM_THREADS}):
            numba.set_num_threads(threads)
            r = timed(lambda g=g: render(g, cam, backend="numba", background=BACKGROUND), reps)
            row["numba"][f"threads_{threads}"] = {
                "fps_best": round(1.0 / r["best_s"], 2),
                "fps_median": round(1.0 / r["median_s"], 2),
                "cpu_ms_per_frame": round(1e3 * r["cpu_s_median"], 1),
                # frames per CPU-second: on one thread the frames/s of a core of its own,
                # robust to other processes taking turns on the machine
                "frames_per_cpu_second": round(1.0 / r["cpu_s_median"], 2),
                **stats_of(r["last"]),
            }
            fast = r["last"]
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        if count in torch_counts:
            pin_torch_to_one_thread()
            with torch.no_grad():
                r = timed(lambda g=g: render(g, cam, backend="torch", background=BACKGROUND), 1)
            ref = r["last"]
            row["torch_reference"] = {
                "fps": round(1.0 / r["best_s"], 3),
                "frames_per_cpu_second": round(1.0 / r["cpu_s_median"], 3),
                "threads": torch.get_num_threads(),
                **stats_of(ref),
            }
            one = row["numba"]["threads_1"]
            row["numba_1_thread_vs_torch_speedup"] = round(
                one["fps_best"] / row["torch_reference"]["fps"], 1
            )
            row["numba_vs_torch_speedup_cpu_time"] = round(
                one["frames_per_cpu_second"] / row["torch_reference"]["frames_per_cpu_second"], 1
            )
            row["parity_psnr_db"] = round(psnr(fast.rgb, ref.rgb), 1)
            row["parity_alpha_max_abs"] = float((fast.alpha - ref.alpha).abs().max())
        else:
            row["torch_reference"] = "skipped: too slow for the time budget at this size"
        rows.append(row)
    return rows


def training_step(g: GaussianSet, cam: Camera, target: torch.Tensor, backend: str):
    leaves = [t.clone().requires_grad_(True) for t in g.tensors()]
    out = render(GaussianSet(*leaves), cam, backend=backend, background=BACKGROUND)
    loss = (out.rgb - target).abs().mean() + 0.1 * out.alpha.mean()
    loss.backward()
    return out, [leaf.grad for leaf in leaves]


def backward_section(count: int, seed: int, reps: int) -> dict:
    cam = bench_camera(320, 240)
    g = make_scene(count, seed)
    target = torch.rand(cam.height, cam.width, 3, generator=torch.Generator().manual_seed(seed))
    training_step(g, cam, target, "numba")  # compile / cache load
    result: dict = {"gaussians": count, "width": 320, "height": 240, "numba": {}}
    for threads in sorted({1, numba.config.NUMBA_NUM_THREADS}):
        numba.set_num_threads(threads)
        r = timed(lambda: training_step(g, cam, target, "numba"), reps)
        result["numba"][f"threads_{threads}"] = {
            "seconds_per_iteration_best": round(r["best_s"], 4),
            "seconds_per_iteration_median": round(r["median_s"], 4),
            "cpu_seconds_per_iteration": round(r["cpu_s_median"], 4),
            **stats_of(r["last"][0]),
        }
        fast_grads = r["last"][1]
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    pin_torch_to_one_thread()
    r = timed(lambda: training_step(g, cam, target, "torch"), 1)
    ref_grads = r["last"][1]
    result["torch_autograd"] = {
        "seconds_per_iteration": round(r["best_s"], 3),
        "cpu_seconds_per_iteration": round(r["cpu_s_median"], 3),
        "threads": torch.get_num_threads(),
    }
    result["numba_1_thread_vs_torch_speedup"] = round(
        r["best_s"] / result["numba"]["threads_1"]["seconds_per_iteration_best"], 1
    )
    names = ("means", "log_scales", "rotations", "opacity_logits", "sh")
    result["gradient_relative_error_vs_torch_float32"] = {
        name: float((a - b).norm() / b.norm())
        for name, a, b in zip(names, fast_grads, ref_grads, strict=True)
    }
    return result


def gsplat_section(counts: list[int], seed: int) -> dict:
    if not torch.cuda.is_available():
        return {"skipped": "no CUDA device on this machine"}
    from services.renderer._gsplat_raster import gsplat_available

    if not gsplat_available():
        return {"skipped": "gsplat is not installed"}
    cam = bench_camera(640, 480)
    rows = []
    for count in counts:
        g = make_scene(count, seed).to("cuda")
        render(g, cam, backend="gsplat")
        torch.cuda.synchronize()

        def frame(g=g):
            out = render(g, cam, backend="gsplat", background=BACKGROUND)
            torch.cuda.synchronize()
            return out

        r = timed(frame, 20)
        ref = render(g, cam, backend="torch", background=BACKGROUND)
        rows.append(
            {
                "gaussians": count,
                "fps_best": round(1.0 / r["best_s"], 1),
                "parity_psnr_db_vs_torch_reference": round(psnr(r["last"].rgb, ref.rgb), 1),
                "tile_pairs": r["last"].stats.tile_pairs,
                "device": torch.cuda.get_device_name(),
            }
        )
    return {"rows": rows}


def stage_section(frames: int, width: int, height: int) -> dict:
    """The render stage's own work on one recorded trajectory of examples/block_into_bowl:
    compose + rasterise both cameras per frame, then lerobot's writer; encode fps per camera
    stream = frames / writer seconds on already-rendered images (both streams encode at once,
    one thread each), for h264 (the default) and libsvtav1 (LeRobot's default) in turn."""
    import shutil
    import tempfile

    import numpy as np

    from services.core.manifest import parse_manifest
    from services.dataset.writer import EpisodeRecord, dataset_features, write_dataset
    from services.renderer.compose import FrameComposer, fallback_scene_splats
    from services.robots import get_robot
    from services.scene.compose import compose_scene

    manifest = parse_manifest((ROOT / "examples/block_into_bowl/manifest.json").read_text())
    scene = compose_scene(manifest)
    robot = get_robot("xarm7")
    splats = fallback_scene_splats(scene, robot)
    comp = FrameComposer(splats, robot, manifest.cameras, size=(width, height), backend="numba")
    home = np.asarray(robot.home)
    poses = {
        o.name: (o.initial_pose.position, o.initial_pose.orientation_wxyz) for o in scene.objects
    }
    comp.render_frame(home, 1.0, poses)  # warm-up (numba cache)
    t0 = time.perf_counter()
    images = []
    for i in range(frames):
        q = home + 0.3 * np.sin(np.arange(7) + i / 10)
        images.append(comp.render_frame(q, 1.0, poses))
    render_s = time.perf_counter() - t0
    state = np.zeros((frames, 8), np.float32)
    encode = {}

    def write(root: Path, n: int, codec: str) -> None:
        write_dataset(
            root,
            "bench/render",
            fps=20,
            robot_type="xarm7",
            features=dataset_features(width, height, list(robot.arm_joints)),
            episodes=[EpisodeRecord(state[:n], state[:n], iter(images[:n]), "bench")],
            vcodec=codec,
        )

    # Warm-up: the first dataset written in a process pays for lerobot's and the codecs'
    # initialisation (about a second), which would go to whichever codec ran first.
    warm = Path(tempfile.mkdtemp(prefix="bench-render-")) / "ds"
    for codec in ("h264", "libsvtav1"):
        write(warm, 4, codec)
    shutil.rmtree(warm.parent, ignore_errors=True)
    for codec in ("h264", "libsvtav1"):  # the default, then LeRobot's own default (baseline)
        root = Path(tempfile.mkdtemp(prefix="bench-render-")) / "ds"
        t0 = time.perf_counter()
        write(root, frames, codec)
        seconds = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in root.rglob("*.mp4"))
        shutil.rmtree(root.parent, ignore_errors=True)
        encode[codec] = {
            "encode_fps_per_camera_stream": frames / seconds,
            "video_bytes_per_frame_both_cameras": size / frames,
        }
    encode_s = frames / encode["h264"]["encode_fps_per_camera_stream"]
    # An accepted BlockIntoBowl demo is about 170 frames at 20 fps (measured in the TAMP bench).
    frames_per_demo = 170
    per_frame = (render_s + encode_s) / frames
    return {
        "width": width,
        "height": height,
        "gaussians": len(comp.compose(home, 1.0, poses)[0].means),
        "frames": frames,
        "render_s_per_frame_both_cameras": render_s / frames,
        "encode_fps_per_camera_stream": frames / encode_s,
        "encode_by_codec": encode,
        "machine_s_per_accepted_demo": per_frame * frames_per_demo,
        "splats": "mesh fallback (the reconstruction's background adds its own Gaussians)",
    }


def print_table(report: dict) -> None:
    columns = [
        ("gaussians", 10), ("numba fps 1t", 13), ("(per cpu-s)", 12), ("numba fps all", 14),
        ("torch fps", 10), ("speedup", 8), ("blend/px", 9), ("tile pairs", 11), ("PSNR", 6),
    ]  # fmt: skip
    print(" ".join(f"{name:>{width}}" for name, width in columns))
    for row in report["forward"]:
        threads = row["numba"]
        one = threads["threads_1"]
        many = threads[max(threads, key=lambda k: int(k.split("_")[1]))]
        ref = row["torch_reference"]
        ref_fps = f"{ref['fps']:.3f}" if isinstance(ref, dict) else "-"
        print(
            f"{row['gaussians']:>10} {one['fps_best']:>13.2f} "
            f"{one['frames_per_cpu_second']:>12.2f} {many['fps_best']:>14.2f} "
            f"{ref_fps:>10} {row.get('numba_1_thread_vs_torch_speedup', '-'):>8} "
            f"{one['blended_per_pixel']:>9} {one['tile_pairs']:>11} "
            f"{row.get('parity_psnr_db', '-'):>6}"
        )
    b = report["backward"]
    print(
        f"training iteration at 320x240, {b['gaussians']} Gaussians: numba "
        f"{b['numba']['threads_1']['seconds_per_iteration_best']:.3f} s (1 thread), torch "
        f"autograd {b['torch_autograd']['seconds_per_iteration']:.2f} s -> "
        f"{b['numba_1_thread_vs_torch_speedup']}x"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "render.json")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="50k only, 2 reps")
    parser.add_argument(
        "--stage-only", action="store_true", help="only the render stage (compose + encode)"
    )
    args = parser.parse_args()
    pin_torch_to_one_thread()
    counts = [50_000] if args.quick else [50_000, 200_000, 500_000]
    reps = 2 if args.quick else args.reps
    started = time.perf_counter()
    report = {
        "timestamp": datetime.now(UTC).isoformat(),
        "machine": machine_info(),
        "threads": {
            "numba_max": numba.config.NUMBA_NUM_THREADS,
            "numba_threading_layer": None,
            "torch": 1,
        },
        "config": {"scene": SCENE, "seed": args.seed, "reps": reps, "counts": counts},
        "notes": [
            "Scene: Gaussians uniform over the frustum of a 640x480 camera (fx 525 px) between "
            "1 and 4 m, log-uniform per-axis sizes, random orientations, SH degree 3.",
            "Forward fps: best of `reps` frames after a warm-up call (numba compile or cache "
            "load excluded; reported as numba_first_call_s). threads_1 is frames/s per core.",
            "Baseline: the torch reference on the same scene and camera in the same run, one "
            "frame, 1 torch thread, no autograd; skipped at 500k (minutes per frame).",
            "Backward: one training iteration = render + L1 loss on rgb + alpha term + "
            "loss.backward(); numba's hand-written backward vs autograd through the reference.",
            "The machine may be shared: compare cpu_ms_per_frame with 1000/fps to see whether "
            "the process had a core to itself.",
        ],
    }
    if not args.stage_only:
        report["forward"] = forward_section(counts, {50_000, 200_000}, args.seed, reps)
        report["threads"]["numba_threading_layer"] = numba.threading_layer()
        report["backward"] = backward_section(50_000, args.seed, reps)
        report["gsplat"] = gsplat_section(counts, args.seed)
    report["stage"] = [stage_section(40 if args.quick else 100, 640, 480)]
    print("render stage:", json.dumps(report["stage"], default=float))
    report["total_seconds"] = round(time.perf_counter() - started, 1)
    if not args.stage_only:
        print_table(report)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=float))
    print(f"wrote {args.out} ({report['total_seconds']} s)")


if __name__ == "__main__":
    main()
