"""Fidelity sweep (issue 16): synthetic captures under the capture generator's photometric
options (shadows, highlights, white-balance drift, sensor noise, phone bitrates, rolling
shutter, brick walls and tiled tables) x {textured, plain} robot x {xArm7, Panda} x seeds,
each through ingest sampling, pycolmap SfM (with the mis-registration filter) and alignment
with both stills and with none. Reports SfM registration, frames dropped as mis-registered,
the robust ground-truth fit (frames it left out) and every estimate's SIM(3) error beside its
per-frame camera errors. Baseline in the same run: the `classic` look (default options) of
each robot, skin and seed. Writes JSON; never asserts."""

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
from services.core.geometry import sim3_error
from services.core.manifest import FrameSamplingParams, parse_manifest
from services.reconstruction.align import align_scene_to_robot
from services.reconstruction.align.surface import PosedRobotSurface
from services.reconstruction.evaluation import (
    camera_pairs,
    fit_truth_robustly,
    per_frame_camera_errors,
    summarise_camera_errors,
)
from services.reconstruction.frames import sample_frames
from services.reconstruction.sfm import run_sfm
from services.synthetic.capture import synthesize_capture
from services.synthetic.photometric import Photometric

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"

# The photometric variants swept; `classic` (the defaults) is the in-run baseline.
VARIANTS: dict[str, Photometric] = {
    "classic": Photometric(),
    "shadows_specular": Photometric(shadows=True, specular=0.8),
    "drift_noise": Photometric(exposure_drift=2.0, white_balance_drift=0.06, sensor_noise=3.0),
    "phone_bitrate": Photometric(video_bitrate_kbps=1200, still_jpeg_quality=70),
    "rolling_shutter": Photometric(rolling_shutter_ms=30.0),
    "brick_tiles": Photometric(wall_material="brick", table_material="tiles"),
    "plain_table": Photometric(table_material="plain"),
}
# The acceptance bounds (mm, degrees, percent scale).
TEXTURED_BOUND = (3.0, 0.3, 0.3)
PLAIN_BOUND = (5.0, 0.5, 0.5)


def within(error: dict | None, bound: tuple[float, float, float]) -> bool | None:
    if error is None:
        return None
    return (
        error["translation_mm"] <= bound[0]
        and error["rotation_deg"] <= bound[1]
        and error["scale_error_percent"] <= bound[2]
    )


def estimate_errors(estimate, truth, pairs, points) -> dict | None:
    """SIM(3) error (over the robot surface points) and per-frame camera errors of one
    estimate against the robust truth fit."""
    if estimate is None:
        return None
    position_mm, angle_deg = per_frame_camera_errors(estimate, pairs.in_sfm, pairs.in_robot)
    return sim3_error(estimate, truth, points=points).to_dict() | {
        "cameras": summarise_camera_errors(position_mm, angle_deg)
    }


def run_case(example, robot, textured, variant, seed, args, work: Path) -> dict:
    t0 = time.perf_counter()
    capture = synthesize_capture(
        EXAMPLES / example / "manifest.json", work / "capture", seed=seed, robot=robot,
        frames=args.frames, size=(args.width, args.height), textured_robot=textured,
        photometric=VARIANTS[variant],
    )  # fmt: skip
    out: dict = {"synth_s": round(time.perf_counter() - t0, 2)}
    manifest = parse_manifest(json.loads(capture.manifest.read_text()))
    ground_truth = json.loads(capture.ground_truth.read_text())
    sampling = sample_frames(
        capture.video, work / "frames", FrameSamplingParams(frame_count=args.sampled)
    )
    source_index = {f.file: f.source_frame_index for f in sampling.frames}
    t0 = time.perf_counter()
    sfm = run_sfm(work / "frames", work / "sfm", intrinsics=manifest.cameras.capture.intrinsics)
    report = sfm.report
    out["sfm"] = {
        "success": sfm.success,
        "reason": sfm.reason,
        "frames": report.frames,
        "registered": report.registered,
        "misregistered": report.misregistered,
        "misregistered_frames": report.misregistered_frames,
        "points": report.points,
        "mean_reprojection_error_px": report.mean_reprojection_error_px,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    if not sfm.success:
        return out
    pairs = camera_pairs(sfm, ground_truth, source_index)
    fit = fit_truth_robustly(pairs)
    truth = fit.robot_base_from_sfm
    out["truth_fit"] = {k: v for k, v in fit.to_dict().items() if k != "robot_base_from_sfm"}
    points = PosedRobotSurface.from_manifest(manifest).sample(2000, np.random.default_rng(0))
    t0 = time.perf_counter()
    both = align_scene_to_robot(
        sfm, manifest, {"fixed": capture.fixed_image, "wrist": capture.wrist_image}
    )
    none = align_scene_to_robot(sfm, manifest, {})
    out["align_s"] = round(time.perf_counter() - t0, 2)
    bound = TEXTURED_BOUND if textured else PLAIN_BOUND
    robot_no_stills = estimate_errors(none.robot_base_from_sfm, truth, pairs, points)
    out["alignment"] = {
        "status": both.status,
        "method": both.method,
        "reason": both.reason,
        "final": estimate_errors(both.robot_base_from_sfm, truth, pairs, points),
        "anchoring": estimate_errors(
            both.anchor.robot_base_from_sfm if both.anchor else None, truth, pairs, points
        ),
        "robot_appearance": estimate_errors(
            both.robot.robot_base_from_sfm if both.robot else None, truth, pairs, points
        ),
        "no_stills_status": none.status,
        "no_stills_reason": none.reason,
        "robot_appearance_no_stills": robot_no_stills,
        "robot_points": both.robot.robot_points if both.robot else None,
    }
    # None: refused (a gate failed or no estimate), the other acceptable outcome.
    out["no_stills_within_bound"] = within(robot_no_stills, bound) if none.success else None
    return out


def row(case: dict) -> str:
    sfm = case["result"]["sfm"]
    align = case["result"].get("alignment") or {}
    outliers = case["result"].get("truth_fit", {}).get("outliers", "-")

    def mm(name):
        e = align.get(name)
        return "-" if e is None else f"{e['translation_mm']:.1f}/{e['cameras']['max_mm']:.0f}"

    return (
        f"{case['robot']:6} {'textured' if case['textured'] else 'plain':8} "
        f"{case['variant']:17} s{case['seed']} reg {sfm['registered']:>2}/{sfm['frames']} "
        f"drop {sfm['misregistered']} out {outliers} "
        f"final {mm('final')} robot {mm('robot_appearance')} "
        f"no-stills {mm('robot_appearance_no_stills')} ({align.get('no_stills_status', '-')})"
    )


def write(args, machine: dict, cases: list[dict]) -> dict:
    """Write the JSON (after every case, so a partial sweep keeps what it measured); the
    summary."""
    no_stills = [c["result"].get("no_stills_within_bound") for c in cases]
    summary = {
        "cases": len(cases),
        "misregistered_frames": sum(c["result"]["sfm"]["misregistered"] for c in cases),
        "truth_fit_outliers": sum(
            c["result"].get("truth_fit", {}).get("outliers", 0) for c in cases
        ),
        "no_stills_within_bound": sum(v is True for v in no_stills),
        "no_stills_outside_bound": sum(v is False for v in no_stills),
        "no_stills_refused": sum(v is None for v in no_stills),
    }
    data = {
        "benchmark": "fidelity",
        "timestamp": datetime.now(UTC).isoformat(),
        "machine": machine,
        "config": vars(args) | {"out": str(args.out)},
        "notes": (
            "errors against the robust truth fit (services.reconstruction.evaluation); "
            "'a/b' in the table: SIM(3) translation error mm / worst per-frame camera error mm; "
            f"bounds textured {TEXTURED_BOUND}, plain {PLAIN_BOUND} (mm, deg, % scale)"
        ),
        "summary": summary,
        "cases": cases,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(data, indent=2, default=str) + "\n")
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "fidelity.json")
    parser.add_argument("--example", default="block_into_bowl")
    parser.add_argument("--robots", default="xarm7,panda")
    parser.add_argument("--skins", default="textured,plain")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--frames", type=int, default=120, help="video frames (30 fps)")
    parser.add_argument("--sampled", type=int, default=48, help="frames ingest keeps")
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--height", type=int, default=360)
    args = parser.parse_args()
    machine = machine_info()
    cases = []
    for robot in args.robots.split(","):
        for skin in args.skins.split(","):
            for variant in args.variants.split(","):
                for seed in (int(s) for s in args.seeds.split(",")):
                    with tempfile.TemporaryDirectory(prefix="dream-bench-fidelity-") as tmp:
                        result = run_case(
                            args.example, robot, skin == "textured", variant, seed, args, Path(tmp)
                        )
                    case = {
                        "robot": robot,
                        "textured": skin == "textured",
                        "variant": variant,
                        "options": VARIANTS[variant].changed(),
                        "seed": seed,
                        "result": result,
                    }
                    cases.append(case)
                    print(row(case), flush=True)
                    summary = write(args, machine, cases)
    summary = write(args, machine, cases)
    print(json.dumps(summary, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
