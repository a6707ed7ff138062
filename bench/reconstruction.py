"""Reconstruction benchmark: the whole fixed cost of turning one 30 s synthetic capture into
aligned, decomposed assets, stage by stage, as the `reconstruct` / `align` / `decompose`
stages run it (ingest sampling, pycolmap SfM with the declared capture intrinsics, the
alignment check, splat training with the `default` preset at 320x240, alignment, asset
decomposition), plus splat training at 640x480 on the shorter `demo` schedule, the alignment
errors of every estimate against the capture's ground truth (anchoring, robot appearance,
the robot-appearance method with no stills), the background's share near the robot, link
splats re-posed by FK vs pybullet's segmentation, and the capture-view PSNR. In-run
baselines: the anchoring closed form from the two still poses alone; one training step with
the rasteriser on one thread (the previous default). `--sweep` instead measures SfM and
alignment over 3 seeds x both robots x both examples at a reduced size. Writes JSON; never
asserts."""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

import numpy as np

from bench._machine import machine_info
from bench.align import error_of, sfm_summary
from services.core.manifest import FrameSamplingParams, parse_manifest
from services.reconstruction.align import align_scene_to_robot
from services.reconstruction.align.surface import PosedRobotSurface
from services.reconstruction.evaluation import truth_from_camera_poses
from services.reconstruction.frames import sample_frames
from services.reconstruction.sfm import run_sfm
from services.synthetic.capture import FPS, synthesize_capture

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
# The targets on this 2-core CPU for a 30 s capture (seconds, dB, mm, deg, %).
TARGETS = {
    "sfm_s": 180.0,
    "splat_iterations_per_s": 5.0,
    "splat_s": 600.0,
    "align_and_decompose_s": 120.0,
    "total_s": 900.0,
    "heldout_psnr_db": 25.0,
    "error_mm": 5.0,
    "error_deg": 0.5,
    "error_percent": 0.5,
    "registered_fraction": 0.9,
    "background_near_robot_fraction": 0.01,
    "link_iou": 0.85,
}


def within_targets(error: dict | None) -> bool:
    return error is not None and (
        error["translation_mm"] <= TARGETS["error_mm"]
        and error["rotation_deg"] <= TARGETS["error_deg"]
        and error["scale_error_percent"] <= TARGETS["error_percent"]
    )


def film(example: str, robot: str | None, seed: int, frames: int, size, work: Path):
    capture = synthesize_capture(
        EXAMPLES / example / "manifest.json", work / "capture", seed=seed, robot=robot,
        frames=frames, size=size,
    )  # fmt: skip
    manifest = parse_manifest(json.loads(capture.manifest.read_text()))
    truth = json.loads(capture.ground_truth.read_text())
    return capture, manifest, truth


def sfm_and_alignment(capture, manifest, ground_truth, sampled: int, work: Path) -> dict:
    """Ingest sampling, SfM, alignment with both stills and with none; timings and errors."""
    out: dict = {}
    t0 = time.perf_counter()
    sampling = sample_frames(
        capture.video, work / "frames", FrameSamplingParams(frame_count=sampled)
    )
    out["ingest_s"] = time.perf_counter() - t0
    source_index = {f.file: f.source_frame_index for f in sampling.frames}
    t0 = time.perf_counter()
    sfm = run_sfm(work / "frames", work / "sfm", intrinsics=manifest.cameras.capture.intrinsics)
    out["sfm_s"] = time.perf_counter() - t0
    out["sfm"] = sfm_summary(sfm) | {"seconds_per_frame": out["sfm_s"] / max(sfm.report.frames, 1)}
    if not sfm.success:
        return out | {"sfm_result": sfm}
    truth = truth_from_camera_poses(sfm, ground_truth, source_index)
    points = PosedRobotSurface.from_manifest(manifest).sample(2000, np.random.default_rng(0))
    stills = {"fixed": capture.fixed_image, "wrist": capture.wrist_image}
    t0 = time.perf_counter()
    both = align_scene_to_robot(sfm, manifest, stills)
    out["align_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    none = align_scene_to_robot(sfm, manifest, {})
    out["align_no_stills_s"] = time.perf_counter() - t0
    anchor = both.anchor
    out["alignment"] = {
        "status": both.status,
        "reason": both.reason,
        "method": both.method,
        "final": error_of(both.robot_base_from_sfm, truth, points),
        "baseline_anchoring_closed_form": error_of(
            anchor.closed_form if anchor else None, truth, points
        ),
        "anchoring": error_of(anchor.robot_base_from_sfm if anchor else None, truth, points),
        "robot_appearance_from_anchoring": error_of(
            both.robot.robot_base_from_sfm if both.robot else None, truth, points
        ),
        "robot_appearance_no_stills": error_of(none.robot_base_from_sfm, truth, points),
        "no_stills_status": none.status,
        "no_stills_reason": none.reason,
        "disagreement": None if both.disagreement is None else both.disagreement.to_dict(),
        "robot_points": both.robot.robot_points if both.robot else None,
        "timings_s": both.timings_s,
        "no_stills_timings_s": none.timings_s,
    }
    return out | {"sfm_result": sfm, "alignment_result": both, "truth": truth}


def train(sfm, frames: Path, preset: str, **overrides) -> tuple[dict, object]:
    from services.reconstruction.splat import SplatTrainParams, train_from_colmap

    params = SplatTrainParams.preset(preset, **overrides)
    t0 = time.perf_counter()
    result = train_from_colmap(sfm.load_model(), frames, params)
    seconds = time.perf_counter() - t0
    summary = {
        "preset": preset,
        "overrides": overrides,
        "resolution": list(result.resolution),
        "iterations": result.iterations,
        "gaussians": result.n_gaussians,
        "iterations_per_s": result.iterations_per_second,
        "heldout_psnr_db": result.heldout_psnr,
        "heldout_psnr_initial_db": result.heldout_psnr_initial,
        "train_psnr_db": result.train_psnr,
        "heldout_views": result.heldout_views,
        "seconds": seconds,
        "threads": {"torch": params.num_threads, "raster": params.raster_threads},
    }
    return summary, result


def one_thread_baseline(result, frames: Path, sfm) -> dict:
    """One training step on the trained splat: the rasteriser on 2 threads (default) vs 1."""
    import numba
    import torch
    from PIL import Image

    from services.reconstruction.splat.colmap_data import colmap_training_data
    from services.reconstruction.splat.losses import ssim
    from services.renderer import GaussianSet, render

    data = colmap_training_data(sfm.load_model(), frames)
    camera = data.cameras[1].scaled(*result.resolution)
    with Image.open(data.image_paths[1]) as im:
        rgb = im.convert("RGB").resize(result.resolution, Image.BILINEAR)
    target = torch.from_numpy(np.asarray(rgb, np.float32) / 255.0)

    def step() -> float:
        leaves = [t.detach().clone().requires_grad_(True) for t in result.gaussians.tensors()]
        t0 = time.perf_counter()
        out = render(GaussianSet(*leaves), camera, backend="numba")
        loss = 0.8 * (out.rgb - target).abs().mean() + 0.2 * (1.0 - ssim(out.rgb, target))
        loss.backward()
        return time.perf_counter() - t0

    torch.set_num_threads(1)
    timings = {}
    for threads in (2, 1):
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        step()
        timings[f"raster_{threads}_threads_s"] = min(step() for _ in range(3))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    return {"gaussians": len(result.gaussians), "step": timings}


def decompose_and_check(splat, alignment, manifest, capture) -> dict:
    """Bake the alignment, decompose, then the issue's asset checks and the capture view."""
    from PIL import Image

    from services.reconstruction.decompose import (
        bake_alignment,
        decompose_scene,
        render_capture_view,
    )
    from services.robots import get_robot
    from services.scene.compose import compose_scene

    robot = get_robot(manifest.robot.name)
    t0 = time.perf_counter()
    scene = compose_scene(manifest)
    g_base = bake_alignment(splat.gaussians, alignment.robot_base_from_sfm)
    result = decompose_scene(g_base, robot, manifest.robot.capture_joint_positions, scene)
    seconds = time.perf_counter() - t0
    still = np.asarray(Image.open(capture.fixed_image).convert("RGB"))
    t0 = time.perf_counter()
    psnr, _ = render_capture_view(result.scene_splats(), robot, manifest, still)
    view_s = time.perf_counter() - t0
    return {
        "seconds": seconds,
        "capture_view_s": view_s,
        "capture_view_psnr_db": psnr,
        "background_near_robot_fraction": result.stats.background_near_robot_fraction,
        "link_sources": dict(result.link_sources),
        "link_iou": link_iou(result, robot, scene, manifest),
        "stats": result.stats.to_dict(),
    }


def link_iou(result, robot, scene, manifest) -> dict:
    """The reconstructed link splats re-posed by FK at a new configuration vs pybullet's
    segmentation of the same links (fixed camera and a side camera, 640x480): IoU of the
    whole arm and of every link covering at least 600 pixels in pybullet's mask."""
    import pybullet as p
    from scipy.spatial.transform import Rotation

    from services.core.manifest import Intrinsics, Pose
    from services.planner.sim.world import World
    from services.renderer import Camera
    from services.renderer.compose import FrameComposer, RobotRig

    composer = FrameComposer(result.scene_splats(), robot, manifest.cameras, size=(640, 480))
    q = (
        np.asarray(manifest.robot.capture_joint_positions)
        + np.array([0.2, 0.15, -0.1, 0.2, 0.3, 0.4, 0.5])[
            : len(manifest.robot.capture_joint_positions)
        ]
    )
    poses = composer.link_poses(q, 1.0)
    cameras = {
        "fixed": composer.front,
        "side": Camera.look_at((1.3, 1.0, 0.9), (0.2, 0.0, 0.3), width=640, height=480, fx=520),
    }
    out: dict = {}
    with World(scene, visuals=True) as world:
        world.set_arm(q)
        world.step(1)
        body, client = world.bodies["robot"], world.client_id
        names = {-1: p.getBodyInfo(body, physicsClientId=client)[0].decode()}
        for j in range(p.getNumJoints(body, physicsClientId=client)):
            names[j] = p.getJointInfo(body, j, physicsClientId=client)[12].decode()
        for view, cam in cameras.items():
            intr = Intrinsics(
                width=cam.width, height=cam.height, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy
            )
            T = cam.world_from_camera
            x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
            seg = world.render_camera(
                intr, Pose(position=tuple(T[:3, 3]), orientation_wxyz=(w, x, y, z))
            ).segmentation
            on_robot = (seg >= 0) & ((seg & ((1 << 24) - 1)) == body)
            link_of = np.where(on_robot, (seg >> 24) - 1, -2)
            ours = composer.render_view(result.rig.posed(poses), cam).alpha.numpy() > 0.5
            ious = {"arm": float((ours & on_robot).sum() / max((ours | on_robot).sum(), 1))}
            # Which link each pixel shows in our render: the nearest of the links covering it
            # (pybullet's mask shows only the visible part of each link too).
            depth = np.full((len(result.rig.links), cam.height, cam.width), np.inf)
            for k, name in enumerate(result.rig.links):
                single = RobotRig({name: result.rig.links[name]})
                view_k = composer.render_view(single.posed(poses), cam)
                cover = view_k.alpha.numpy() > 0.5
                depth[k][cover] = view_k.depth.numpy()[cover]
            nearest = np.where(np.isfinite(depth).any(0), depth.argmin(0), -1)
            for index, name in names.items():
                mask = link_of == index
                if mask.sum() >= 600 and name in result.rig.links:
                    mine = nearest == list(result.rig.links).index(name)
                    ious[name] = float((mine & mask).sum() / max((mine | mask).sum(), 1))
            out[view] = ious
    return out


def full_run(args) -> dict:
    with tempfile.TemporaryDirectory(prefix="dream-bench-reconstruction-") as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        frames = round(args.seconds * FPS)
        capture, manifest, ground_truth = film(
            args.example, args.robot, args.seed, frames, (args.width, args.height), work
        )
        capture_s = time.perf_counter() - t0
        part = sfm_and_alignment(capture, manifest, ground_truth, args.sampled, work)
        sfm, alignment = part.pop("sfm_result"), part.pop("alignment_result", None)
        part.pop("truth", None)
        result = {
            "capture": capture.summary() | {"seconds": args.seconds, "synth_s": capture_s},
            **part,
        }
        if alignment is None or not alignment.success:
            return result | {"stopped": "alignment failed: no splat training"}
        overrides = {"iterations": args.iterations} if args.iterations else {}
        splat320, trained = train(sfm, work / "frames", "default", **overrides)
        result["splat_320x240"] = splat320
        result["splat_baseline"] = one_thread_baseline(trained, work / "frames", sfm)
        if not args.skip_hires:
            result["splat_640x480"], _ = train(
                sfm, work / "frames", "demo", max_width=640, iterations=args.hires_iterations,
                eval_every=0,
            )  # fmt: skip
        result["decompose"] = decompose_and_check(trained, alignment, manifest, capture)
    # What a job pays: ingest, SfM, the alignment check before training and the align stage
    # (the same alignment twice), training, decomposition and the capture-view render.
    align_twice = 2 * result["align_s"]
    decompose_s = result["decompose"]["seconds"] + result["decompose"]["capture_view_s"]
    result["fixed_cost_s"] = {
        "ingest": result["ingest_s"],
        "sfm": result["sfm_s"],
        "align_check_and_align": align_twice,
        "splat": result["splat_320x240"]["seconds"],
        "decompose": decompose_s,
        "total": result["ingest_s"] + result["sfm_s"] + align_twice
        + result["splat_320x240"]["seconds"] + decompose_s,
    }  # fmt: skip
    cost, splat, alignment_errors = (
        result["fixed_cost_s"],
        result["splat_320x240"],
        result["alignment"],
    )
    worst_iou = min(min(v.values()) for v in result["decompose"]["link_iou"].values())
    result["targets"] = TARGETS
    result["met"] = {
        "sfm_s": cost["sfm"] <= TARGETS["sfm_s"],
        "splat_iterations_per_s": splat["iterations_per_s"] >= TARGETS["splat_iterations_per_s"],
        "splat_s": splat["seconds"] <= TARGETS["splat_s"],
        "align_and_decompose_s": cost["align_check_and_align"] + cost["decompose"]
        <= TARGETS["align_and_decompose_s"],
        "total_s": cost["total"] <= TARGETS["total_s"],
        "heldout_psnr_db": (splat["heldout_psnr_db"] or 0) >= TARGETS["heldout_psnr_db"],
        "registered_fraction": result["sfm"]["registered_fraction"]
        >= TARGETS["registered_fraction"],
        "final_error": within_targets(alignment_errors["final"]),
        "robot_appearance_no_stills_error": within_targets(
            alignment_errors["robot_appearance_no_stills"]
        ),
        "background_near_robot_fraction": result["decompose"]["background_near_robot_fraction"]
        < TARGETS["background_near_robot_fraction"],
        "link_iou": worst_iou >= TARGETS["link_iou"],
    }
    return result


def sweep(args) -> dict:
    rows = []
    for example in ("block_into_bowl", "fruit_packing"):
        for robot in ("xarm7", "panda"):
            for seed in args.seeds:
                with tempfile.TemporaryDirectory(prefix="dream-bench-sweep-") as tmp:
                    work = Path(tmp)
                    capture, manifest, truth = film(
                        example, robot, seed, args.sweep_frames, (args.width, args.height), work
                    )
                    part = sfm_and_alignment(capture, manifest, truth, args.sampled, work)
                for key in ("sfm_result", "alignment_result", "truth"):
                    part.pop(key, None)
                row = {"example": example, "robot": robot, "seed": seed, **part}
                errors = part.get("alignment", {})
                row["met"] = {
                    "registered_fraction": part["sfm"]["registered_fraction"] >= 0.9,
                    "final": within_targets(errors.get("final")),
                    "anchoring": within_targets(errors.get("anchoring")),
                    "robot_appearance_from_anchoring": within_targets(
                        errors.get("robot_appearance_from_anchoring")
                    ),
                    "robot_appearance_no_stills": within_targets(
                        errors.get("robot_appearance_no_stills")
                    ),
                }
                rows.append(row)
                print(
                    f"{example:16s} {robot:6s} seed {seed}: "
                    f"{part['sfm']['registered']}/{part['sfm']['frames']} registered, "
                    + ", ".join(f"{k} {'ok' if v else 'MISSED'}" for k, v in row["met"].items()),
                    flush=True,
                )
    met = {k: sum(r["met"][k] for r in rows) for k in rows[0]["met"]}
    return {"cases": rows, "met_counts": met, "cases_total": len(rows)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--example", default="block_into_bowl")
    parser.add_argument("--robot", default=None, help="override the example's robot")
    parser.add_argument("--seconds", type=float, default=30.0, help="capture length")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument(
        "--sampled", type=int, default=FrameSamplingParams().frame_count,
        help="frames ingest keeps (its default)",
    )  # fmt: skip
    parser.add_argument("--iterations", type=int, default=0, help="0: the preset's 3000")
    parser.add_argument(
        "--hires-iterations", type=int, default=1500, help="640x480 run (`demo` schedule)"
    )
    parser.add_argument("--skip-hires", action="store_true")
    parser.add_argument("--sweep", action="store_true", help="3 seeds x 2 robots x 2 examples")
    parser.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13])
    parser.add_argument("--sweep-frames", type=int, default=96, help="video frames per case")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    name = "reconstruction_sweep" if args.sweep else "reconstruction"
    out = args.out or ROOT / "build" / "bench" / f"{name}.json"
    started = time.perf_counter()
    machine = machine_info()
    body = sweep(args) if args.sweep else full_run(args)
    result = {
        "benchmark": name,
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine | {"load_average_at_end": os.getloadavg()},
        "config": vars(args) | {"out": str(out)},
        **body,
        "bench_seconds": time.perf_counter() - started,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2, default=float) + "\n")
    if not args.sweep:
        print(json.dumps({k: result.get(k) for k in ("fixed_cost_s", "met")}, indent=2))
    print(f"wrote {out} in {result['bench_seconds']:.0f} s")


if __name__ == "__main__":
    main()
