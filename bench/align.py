"""Marker-free alignment benchmark on one synthetic capture (block_into_bowl, xarm7): SfM time
and registered fraction (incremental vs global mapper), then align_scene_to_robot; each
estimate's error against the ground truth and their disagreement. Baseline in the same run:
the anchoring closed form from the two still poses alone (no reprojection refinement).
Also: the capture intrinsics estimated instead of given, the fixed still alone (its pose
fixes all but the scale, which the robot appearance recovers), and the robot-appearance
method with no stills (FPFH + RANSAC on points voted by oracle masks). Writes JSON; never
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
from PIL import Image, ImageFilter

from bench._machine import machine_info
from services.core.geometry import Sim3, sim3_error
from services.core.manifest import FrameSamplingParams, Intrinsics, parse_manifest
from services.reconstruction.align import align_scene_to_robot
from services.reconstruction.align.appearance import align_by_robot_appearance
from services.reconstruction.align.observations import ModelObservations, projected_robot_masks
from services.reconstruction.align.surface import PosedRobotSurface
from services.reconstruction.evaluation import truth_from_camera_poses
from services.reconstruction.frames import sample_frames
from services.reconstruction.sfm import SfmParams, SfmResult, run_sfm
from services.synthetic.capture import synthesize_capture

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "block_into_bowl" / "manifest.json"


def sfm_summary(result: SfmResult) -> dict:
    report = result.report
    total = report.timings_s.get("total_s", 0.0)
    return {
        "success": result.success,
        "reason": result.reason,
        "frames": report.frames,
        "registered": report.registered,
        "registered_fraction": report.registered_fraction,
        "points": report.points,
        "mean_reprojection_error_px": report.mean_reprojection_error_px,
        "mean_track_length": report.mean_track_length,
        "camera": report.camera,
        "timings_s": report.timings_s,
        "seconds_per_frame": total / max(report.frames, 1),
    }


def error_of(estimate: Sim3 | None, truth: Sim3, points: np.ndarray) -> dict | None:
    return None if estimate is None else sim3_error(estimate, truth, points=points).to_dict()


def align_summary(sfm, manifest, capture: Path, truth: Sim3, points: np.ndarray) -> dict:
    t0 = time.perf_counter()
    result = align_scene_to_robot(
        sfm,
        manifest,
        {"fixed": capture / "fixed_camera.png", "wrist": capture / "wrist_camera.png"},
    )
    wall = time.perf_counter() - t0
    anchor, robot = result.anchor, result.robot
    return {
        "status": result.status,
        "reason": result.reason,
        "method": result.method,
        "seconds": wall,
        "final_error": error_of(result.robot_base_from_sfm, truth, points),
        "baseline_anchoring_closed_form_error": error_of(
            anchor.closed_form if anchor else None, truth, points
        ),
        "anchoring_error": error_of(anchor.robot_base_from_sfm if anchor else None, truth, points),
        "robot_appearance_error": error_of(robot.robot_base_from_sfm, truth, points),
        "disagreement": None if result.disagreement is None else result.disagreement.to_dict(),
        "anchoring": None if anchor is None else anchor.to_dict(),
        "robot_appearance": robot.to_dict(),
        "gates": [g.to_dict() for g in result.gates],
        "timings_s": result.timings_s,
    }


def fixed_only_summary(
    sfm, manifest, capture: Path, truth: Sim3, points: np.ndarray, wrist: Path | None = None
) -> dict:
    """The fixed still alone (or with a `wrist` still that does not register): its pose fixes
    all but the scale, which the robot's points and then its GrabCut outline fix."""
    t0 = time.perf_counter()
    stills = {"fixed": capture / "fixed_camera.png"} | ({"wrist": wrist} if wrist else {})
    result = align_scene_to_robot(sfm, manifest, stills)
    return {
        "status": result.status,
        "reason": result.reason,
        "method": result.method,
        "seconds": time.perf_counter() - t0,
        "error": error_of(result.robot_base_from_sfm, truth, points),
        "spread": result.robot.spread,
        "mask_agreement_iou": result.robot.mask_agreement_iou,
    }


def no_stills_summary(sfm, manifest, truth: Sim3, points: np.ndarray) -> dict:
    """The robot-appearance method without any stills, two ways: with no masks (the pose
    search over the support plane, then GrabCut masks of the frames: what a job does), and
    with masks from an oracle
    segmentation (the posed model at the true pose: what a segmentation backend would give),
    FPFH + RANSAC, scaled ICP, then the silhouette term; and the same without the term."""

    from services.reconstruction.align.params import RobotAlignParams

    surface = PosedRobotSurface.from_manifest(manifest)
    observations = ModelObservations.from_model(sfm.load_model())
    t0 = time.perf_counter()
    searched = align_scene_to_robot(sfm, manifest, {})
    search_s = time.perf_counter() - t0
    oracle = projected_robot_masks(surface, truth, 0.0)
    runs = {}
    for name, params in (
        ("oracle_masks", RobotAlignParams()),
        ("oracle_masks_without_silhouette", RobotAlignParams(silhouette_views=0)),
    ):  # fmt: skip
        t0 = time.perf_counter()
        result = align_by_robot_appearance(observations, surface, masks=oracle, params=params)
        runs[name] = {
            "status": result.status,
            "reason": result.reason,
            "seconds": time.perf_counter() - t0,
            "coarse_error": error_of(result.initial, truth, points),
            "error": error_of(result.robot_base_from_sfm, truth, points),
            "rounds": list(result.rounds),
        }
    return {
        "pose_search": {
            "status": searched.status,
            "reason": searched.reason,
            "seconds": search_s,
            "error": error_of(searched.robot_base_from_sfm, truth, points),
        },
        **runs,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=120, help="video frames rendered")
    parser.add_argument("--sampled", type=int, default=48, help="frames ingest keeps")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--plain-robot", action="store_true", help="no texture on the arm")
    parser.add_argument("--skip-global", action="store_true")
    parser.add_argument("--skip-estimated", action="store_true")
    parser.add_argument("--skip-no-stills", action="store_true")
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "align.json")
    args = parser.parse_args()
    machine = machine_info()
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="dream-bench-align-") as tmp:
        work = Path(tmp)
        capture = work / "capture"
        shot = synthesize_capture(
            EXAMPLE,
            capture,
            seed=args.seed,
            frames=args.frames,
            size=(args.width, args.height),
            textured_robot=not args.plain_robot,
        )
        ground_truth = json.loads((capture / "ground_truth.json").read_text())
        manifest = parse_manifest(json.loads((capture / "manifest.json").read_text()))
        t0 = time.perf_counter()
        report = sample_frames(
            capture / "capture.mp4",
            work / "frames",
            FrameSamplingParams(frame_count=args.sampled),
        )
        ingest_s = time.perf_counter() - t0
        source_index = {f.file: f.source_frame_index for f in report.frames}
        intrinsics = Intrinsics(**ground_truth["frames"][0]["intrinsics"])
        surface_points = PosedRobotSurface.from_manifest(manifest).sample(
            2000, np.random.default_rng(0)
        )

        runs = {}
        sfm = run_sfm(work / "frames", work / "sfm", intrinsics=intrinsics)
        runs["incremental"] = sfm_summary(sfm)
        if not args.skip_global:
            runs["global"] = sfm_summary(
                run_sfm(
                    work / "frames",
                    work / "sfm_global",
                    intrinsics=intrinsics,
                    params=SfmParams(mapper="global"),
                )
            )
        truth = truth_from_camera_poses(sfm, ground_truth, source_index)
        alignment = align_summary(sfm, manifest, capture, truth, surface_points)

        estimated = None
        if not args.skip_estimated:
            sfm_est = run_sfm(work / "frames", work / "sfm_estimated")
            truth_est = truth_from_camera_poses(sfm_est, ground_truth, source_index)
            estimated = {
                "sfm": sfm_summary(sfm_est),
                "alignment": align_summary(sfm_est, manifest, capture, truth_est, surface_points),
            }
        fixed_only = fixed_only_summary(sfm, manifest, capture, truth, surface_points)
        # A featureless wrist still (the wrist camera's view blurred away): it must not
        # register, and the fixed still + the robot must stand in, or refuse, naming it.
        blurred = work / "wrist_blurred.png"
        Image.open(capture / "wrist_camera.png").filter(ImageFilter.GaussianBlur(12)).save(blurred)
        weak_wrist = fixed_only_summary(
            sfm, manifest, capture, truth, surface_points, wrist=blurred
        )
        no_stills = None
        if not args.skip_no_stills:
            no_stills = no_stills_summary(sfm, manifest, truth, surface_points)

    result = {
        "benchmark": "align",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {**machine, "load_average_at_end": list(os.getloadavg())},
        "config": vars(args) | {"out": str(args.out), "example": EXAMPLE.parent.name},
        "capture": shot.summary() | {"robot_textured": not args.plain_robot},
        "ingest": {"seconds": ingest_s, "kept": len(report.frames)},
        "sfm": runs,
        "alignment": alignment,
        "estimated_intrinsics": estimated,
        "fixed_still_only": fixed_only,
        "fixed_still_featureless_wrist": weak_wrist,
        "robot_appearance_without_stills": no_stills,
        "total_seconds": time.perf_counter() - started,
        "notes": [
            "truth: the similarity fitted to all registered SfM camera poses vs their true "
            "poses (ground_truth.json); errors are sim3_error(estimate, truth): translation "
            "of the robot base origin, rotation angle, scale ratio, and the max/rms "
            "displacement of 2000 points on the posed robot surface",
            "baseline: the anchoring closed form from the two still poses alone; "
            "anchoring_error: after the joint reprojection refinement; final: the estimate "
            "align_scene_to_robot returns",
            "robot_appearance_without_stills: pose_search is what a job without stills "
            "does; the oracle_masks runs use the posed model projected at the true pose as "
            "the segmentation (FPFH + RANSAC + ICP + silhouette term), not a real backend",
        ],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=float) + "\n")
    rows = [
        ("baseline (closed form)", alignment["baseline_anchoring_closed_form_error"]),
        ("anchoring (refined)", alignment["anchoring_error"]),
        ("robot appearance", alignment["robot_appearance_error"]),
        ("final", alignment["final_error"]),
    ]
    if estimated:
        rows.append(("final, estimated intr.", estimated["alignment"]["final_error"]))
    rows.append(("fixed still only", fixed_only["error"]))
    rows.append(("fixed + featureless wrist", weak_wrist["error"]))
    if no_stills:
        rows.append(("robot, no stills (search)", no_stills["pose_search"]["error"]))
        rows.append(("robot, oracle masks", no_stills["oracle_masks"]["error"]))
        rows.append(("  without silhouette", no_stills["oracle_masks_without_silhouette"]["error"]))
    print(f"{'estimate':28s} {'mm':>8s} {'deg':>8s} {'scale %':>8s}")
    for name, err in rows:
        if err is None:
            print(f"{name:28s} {'-':>8s}")
            continue
        print(
            f"{name:28s} {err['translation_mm']:8.2f} {err['rotation_deg']:8.3f} "
            f"{err['scale_error_percent']:8.3f}"
        )
    for name, run in runs.items():
        print(
            f"sfm {name}: {run['registered']}/{run['frames']} registered, "
            f"{run['timings_s'].get('total_s', 0):.1f} s ({run['seconds_per_frame']:.2f} s/frame)"
        )
    print(f"wrote {args.out} in {result['total_seconds']:.0f} s")


if __name__ == "__main__":
    main()
