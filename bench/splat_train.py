"""Splat-training benchmark: one synthetic capture of examples/block_into_bowl, SfM with
pycolmap (run_sfm), then train_from_colmap at 320x240 with a preset (numba CPU backend);
reports iterations/s, Gaussians, held-out PSNR and seconds, with one autograd iteration
through the torch reference rasteriser as the in-run baseline. Writes JSON; never asserts."""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numba
import numpy as np
import torch

from bench._machine import machine_info
from services.core.manifest import FrameSamplingParams, Intrinsics
from services.reconstruction.frames import sample_frames
from services.reconstruction.sfm import run_sfm
from services.reconstruction.splat import SplatTrainParams, save_splats
from services.reconstruction.splat.colmap_data import colmap_training_data
from services.reconstruction.splat.losses import ssim
from services.reconstruction.splat.trainer import train_splats
from services.renderer import GaussianSet, render
from services.synthetic.capture import synthesize_capture

ROOT = Path(__file__).resolve().parents[1]

EXAMPLE = ROOT / "examples" / "block_into_bowl" / "manifest.json"
# The CPU targets for splat training (2-core machine, 30 s capture, 320x240).
TARGETS = {
    "gaussians": 100_000,
    "iterations": 3000,
    "iterations_per_second": 5.0,
    "seconds": 600.0,
    "heldout_psnr_db": 25.0,
}


def capture_and_sfm(work: Path, frames: int, size: tuple[int, int], seed: int) -> dict:
    """Film the example, sample the frames like ingest, run SfM with the capture camera's
    intrinsics (as the manifest would give them); return paths, timings and the SfM report."""
    started = time.perf_counter()
    capture = synthesize_capture(EXAMPLE, work / "capture", seed=seed, frames=frames, size=size)
    capture_s = time.perf_counter() - started
    truth = json.loads(capture.ground_truth.read_text())
    t0 = time.perf_counter()
    sampling = sample_frames(
        capture.video, work / "images", FrameSamplingParams(frame_count=frames, blur_ratio=0.0)
    )
    sample_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    sfm = run_sfm(
        work / "images", work / "sfm", intrinsics=Intrinsics(**truth["frames"][0]["intrinsics"])
    )
    return {
        "images_dir": work / "images",
        "sfm": sfm,
        "timings_s": {
            "capture": round(capture_s, 2),
            "sample_frames": round(sample_s, 2),
            "sfm": round(time.perf_counter() - t0, 2),
        },
        "sampled_frames": len(sampling.frames),
    }


def one_iteration(g: GaussianSet, camera, target: torch.Tensor, backend: str) -> dict:
    """Wall and CPU seconds of one training step's render + L1/D-SSIM loss + backward."""
    leaves = [t.detach().clone().requires_grad_(True) for t in g.tensors()]
    c0, t0 = time.process_time(), time.perf_counter()
    out = render(GaussianSet(*leaves), camera, backend=backend)
    loss = 0.8 * (out.rgb - target).abs().mean() + 0.2 * (1.0 - ssim(out.rgb, target))
    loss.backward()
    return {
        "seconds": round(time.perf_counter() - t0, 3),
        "cpu_seconds": round(time.process_time() - c0, 3),
        "loss": float(loss.detach()),
    }


def baseline_section(result, data, params: SplatTrainParams) -> dict:
    """One iteration on the trained splat and the first training view at the training
    resolution: numba's hand-written backward vs autograd through the torch reference."""
    camera = data.cameras[1].scaled(*result.resolution)
    from PIL import Image

    with Image.open(data.image_paths[1]) as im:
        target = torch.from_numpy(
            np.asarray(im.convert("RGB").resize(result.resolution, Image.BILINEAR), np.float32)
            / 255.0
        )
    g = result.gaussians
    torch.set_num_threads(max(params.num_threads, 1))
    numba.set_num_threads(max(params.raster_threads or params.num_threads, 1))
    one_iteration(g, camera, target, "numba")  # warm (cache load)
    fast = min(
        (one_iteration(g, camera, target, "numba") for _ in range(3)), key=lambda r: r["seconds"]
    )
    reference = one_iteration(g, camera, target, "torch")
    return {
        "gaussians": len(g),
        "resolution": list(result.resolution),
        "threads": {"torch": torch.get_num_threads(), "numba": numba.get_num_threads()},
        "numba_iteration": fast,
        "torch_reference_iteration": reference,
        "speedup": round(reference["seconds"] / fast["seconds"], 1),
    }


def print_table(report: dict) -> None:
    t = report["training"]
    psnr_change = f"{t['heldout_psnr_initial']:.2f} -> {t['heldout_psnr']:.2f}"
    rows = [
        ("frames registered", f"{report['sfm']['registered']} / {report['sfm']['frames']}"),
        ("SfM points (initial Gaussians)", report["sfm"]["points"]),
        ("resolution", "x".join(map(str, t["resolution"]))),
        ("iterations", t["iterations"]),
        ("iterations / s", t["iterations_per_second"]),
        ("training seconds", t["train_seconds"]),
        ("Gaussians", t["n_gaussians"]),
        ("held-out PSNR dB (start -> end)", psnr_change),
        ("train PSNR dB", round(t["train_psnr"], 2)),
        ("numba iteration s", report["baseline"]["numba_iteration"]["seconds"]),
        ("torch reference iteration s", report["baseline"]["torch_reference_iteration"]["seconds"]),
        ("speedup", report["baseline"]["speedup"]),
    ]
    width = max(len(name) for name, _ in rows)
    print(f"splat training ({report['config']['preset']} preset)")
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "splat_train.json")
    parser.add_argument("--preset", default="demo", choices=("smoke", "demo", "default", "quality"))
    parser.add_argument("--iterations", type=int, help="override the preset's iterations")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--work", type=Path, help="keep capture, SfM and splat here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    import pycolmap

    pycolmap.logging.minloglevel = 1  # warnings and errors only
    started = time.perf_counter()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-splat-"))
    try:
        staged = capture_and_sfm(work, args.frames, (640, 480), args.seed)
        sfm = staged["sfm"]
        if not sfm.success:
            raise SystemExit(f"SfM failed: {sfm.reason}")
        overrides = {"iterations": args.iterations} if args.iterations else {}
        params = SplatTrainParams.preset(args.preset, max_width=320, **overrides)
        data = colmap_training_data(sfm.model_path, staged["images_dir"])
        result = train_splats(
            data.image_paths,
            data.cameras,
            data.points,
            data.colors,
            params,
            progress=lambda it, loss, p: print(f"  iter {it}: loss {loss:.4f}, PSNR {p:.2f} dB"),
        )
        save_splats(result, work / "splat")
        baseline = baseline_section(result, data, params)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    report = {
        "timestamp": datetime.now(UTC).isoformat(),
        "machine": machine_info(),
        "config": {
            "example": str(EXAMPLE.relative_to(ROOT)),
            "capture_frames": args.frames,
            "capture_size": [640, 480],
            "seed": args.seed,
            "preset": args.preset,
        },
        "notes": [
            "Capture: synthesize_capture (pybullet TinyRenderer, H.264) of the example; frames "
            "sampled by the ingest sampler; SfM by run_sfm with the capture intrinsics fixed.",
            "Training: train_splats on every registered frame (every 8th held out), images "
            "downscaled to 320 px wide, numba CPU backend, params.num_threads threads.",
            "iterations_per_second = iterations / train_seconds (the optimisation loop, held-out "
            "evaluations every eval_every iterations included).",
            "Baseline: one training step (render + L1/D-SSIM + backward) on the trained splat, "
            "numba's hand-written backward (best of 3) vs autograd through the torch reference "
            "(one step), same threads, same run.",
        ],
        "stage_seconds": staged["timings_s"],
        "sampled_frames": staged["sampled_frames"],
        "sfm": sfm.report.to_dict(),
        "training": result.to_dict(),
        "baseline": baseline,
        "targets": TARGETS,
        "total_seconds": round(time.perf_counter() - started, 1),
    }
    print_table(report)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=float) + "\n")
    print(f"wrote {args.out} ({report['total_seconds']} s)")


if __name__ == "__main__":
    main()
