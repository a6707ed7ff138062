"""SfM's rolling-shutter refinement (issue 16): synthetic captures filmed with a rolling shutter
of known readout, each reconstructed twice from the same sampled frames: without the
refinement (the in-run baseline, COLMAP's global-shutter model) and with it. Reports the
estimated readout and SfM's cameras against the robust truth fit (median mm / deg) both
ways. Writes JSON; never asserts."""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

from bench._machine import machine_info
from services.core.manifest import FrameSamplingParams, parse_manifest
from services.reconstruction.evaluation import camera_pairs, fit_truth_robustly
from services.reconstruction.frames import frame_times, sample_frames
from services.reconstruction.sfm import SfmParams, run_sfm
from services.synthetic.capture import synthesize_capture
from services.synthetic.photometric import Photometric

ROOT = Path(__file__).resolve().parents[1]


def run_case(robot: str, readout_ms: float, seed: int, args, work: Path) -> dict:
    capture = synthesize_capture(
        ROOT / "examples" / args.example / "manifest.json", work / "capture", seed=seed,
        robot=robot, frames=args.frames, size=(args.width, args.height),
        textured_robot=True, photometric=Photometric(rolling_shutter_ms=readout_ms),
    )  # fmt: skip
    manifest = parse_manifest(json.loads(capture.manifest.read_text()))
    sampled = sample_frames(
        capture.video, work / "frames", FrameSamplingParams(frame_count=args.sampled)
    )
    truth = json.loads(capture.ground_truth.read_text())
    source_index = {f.file: f.source_frame_index for f in sampled.frames}
    out: dict = {"robot": robot, "readout_ms": readout_ms, "seed": seed}
    for name, params in (("baseline", SfmParams(rolling_shutter=False)), ("refined", SfmParams())):
        t0 = time.perf_counter()
        sfm = run_sfm(
            work / "frames", work / f"sfm_{name}", intrinsics=manifest.cameras.capture.intrinsics,
            frame_times=frame_times(sampled.frames), params=params,
        )  # fmt: skip
        seconds = time.perf_counter() - t0
        if not sfm.success:
            out[name] = {"success": False, "reason": sfm.reason}
            continue
        cameras = fit_truth_robustly(camera_pairs(sfm, truth, source_index)).inlier_cameras
        out[name] = {
            "success": True,
            "registered": sfm.report.registered,
            "cameras_vs_truth": cameras,
            "rolling_shutter": sfm.report.rolling_shutter,
            "sfm_s": round(seconds, 2),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "rolling.json")
    parser.add_argument("--example", default="block_into_bowl")
    parser.add_argument("--robots", default="xarm7")
    parser.add_argument("--readouts-ms", default="0,10,20,30")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--frames", type=int, default=120, help="video frames (30 fps)")
    parser.add_argument("--sampled", type=int, default=48, help="frames ingest keeps")
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--height", type=int, default=360)
    args = parser.parse_args()
    cases = []
    for robot in args.robots.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            for readout in (float(r) for r in args.readouts_ms.split(",")):
                with tempfile.TemporaryDirectory(prefix="dream-bench-rolling-") as tmp:
                    case = run_case(robot, readout, seed, args, Path(tmp))
                cases.append(case)
                print(json.dumps(case), flush=True)
                args.out.parent.mkdir(parents=True, exist_ok=True)
                args.out.write_text(
                    json.dumps(
                        {
                            "benchmark": "rolling_shutter",
                            "timestamp": datetime.now(UTC).isoformat(),
                            "machine": machine_info(),
                            "load_average_at_end": os.getloadavg(),
                            "config": {k: str(v) for k, v in vars(args).items()},
                            "cases": cases,
                        },
                        indent=2,
                    )
                    + "\n"
                )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
