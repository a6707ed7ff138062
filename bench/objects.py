"""Object-capture benchmark: for banana, peach and block, a synthetic orbit (held-out seeds,
`dream capture synth-object`), then reconstruct_object as the object stage runs it; records the
per-object fixed cost (seconds by step, target <= 3 min for a 15 s capture on 2 cores) and the
acceptance metrics against the true mesh (Chamfer over the longest extent <= 3 %, volume within
10 %, silhouette IoU from 8 views >= 0.9). Writes build/bench/objects.json; never asserts."""

from __future__ import annotations

import argparse
import json
import os
import time
from datetime import UTC, datetime
from pathlib import Path

from bench._machine import machine_info
from services.cli.objects import write_truth_metrics
from services.core.errors import StageError
from services.reconstruction.objects import reconstruct_object
from services.synthetic.object_capture import synthesize_object_capture

ROOT = Path(__file__).resolve().parents[1]
OBJECTS = ("banana", "peach", "block")
# Held out: the unit tests film seed 4; these are used nowhere else.
SEEDS = {"banana": 101, "peach": 102, "block": 103}
TARGETS = {
    "fixed_cost_s": 180.0,
    "chamfer_fraction": 0.03,
    "volume_ratio_error": 0.10,
    "silhouette_iou": 0.9,
}


def run_one(name: str, seed: int, work: Path, duration_s: float, reuse: bool = False) -> dict:
    t0 = time.perf_counter()
    video, truth_path = (
        work / name / "capture" / "capture.mp4",
        work / name / "capture" / "ground_truth.json",
    )
    if not (reuse and video.exists() and truth_path.exists()):
        capture = synthesize_object_capture(
            name, work / name / "capture", seed=seed, duration_s=duration_s
        )
        video, truth_path = capture.video, capture.ground_truth
    capture_s = time.perf_counter() - t0
    truth = json.loads(truth_path.read_text())
    out = work / name / "object"
    row: dict = {
        "object": name,
        "seed": seed,
        "capture_s": round(capture_s, 1),
        "reused_work": reuse,
    }
    try:
        result = reconstruct_object(video, tuple(truth["size_m"]), out, reuse_work=reuse)
    except StageError as exc:
        return row | {"passed": False, "reason": str(exc)}
    row |= {
        "passed": result.passed,
        "reason": result.reason,
        "fixed_cost_s": round(result.timings_s["total_s"], 1),
        "timings_s": {k: round(v, 1) for k, v in result.timings_s.items()},
        "extent_m": result.extent_m,
        "size_m": truth["size_m"],
        "gates": [g.to_dict() for g in result.gates],
    }
    if result.visual_mesh is not None:
        metrics = write_truth_metrics(out, truth)
        row |= metrics
        row["meets"] = {
            # Reused work skips SfM and training: its cost says nothing about the target.
            "fixed_cost": None if reuse else row["fixed_cost_s"] <= TARGETS["fixed_cost_s"],
            "chamfer": metrics["chamfer_fraction"] <= TARGETS["chamfer_fraction"],
            "volume": abs(metrics["volume_ratio"] - 1) <= TARGETS["volume_ratio_error"],
            "silhouette_iou": metrics["silhouette_iou"] >= TARGETS["silhouette_iou"],
        }
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--objects", nargs="+", default=list(OBJECTS))
    parser.add_argument("--duration-s", type=float, default=15.0)
    parser.add_argument(
        "--seed-offset", type=int, default=0,
        help="added to every object's held-out seed (banana 101, peach 102, block 103): other "
        "captures of the same objects, to check a setting tuned on the default ones",
    )  # fmt: skip
    parser.add_argument("--work", type=Path, default=ROOT / "build" / "bench" / "objects_work")
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "objects.json")
    parser.add_argument(
        "--reuse-work", action="store_true",
        help="keep the captures, SfM models and trained splats an earlier run left in --work and "
        "run only the segmentation, meshing and collision again (for tuning those settings; "
        "the fixed cost then excludes SfM and training)",
    )  # fmt: skip
    args = parser.parse_args()
    machine = machine_info()
    rows = []
    for name in args.objects:
        seed = SEEDS[name] + args.seed_offset
        row = run_one(name, seed, args.work, args.duration_s, args.reuse_work)
        print(json.dumps(row, default=str), flush=True)
        rows.append(row)
    machine["load_average_at_end"] = os.getloadavg()
    result = {
        "benchmark": "objects",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine,
        "duration_s": args.duration_s,
        "targets": TARGETS,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=str) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
