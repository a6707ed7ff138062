"""Fidelity sweep (issue 16): synthetic captures under the capture generator's photometric
options (shadows, highlights, white-balance drift, sensor noise, phone bitrates, rolling
shutter, brick walls and tiled tables) x {textured, plain} robot x {xArm7, Panda} x seeds,
each through ingest sampling, pycolmap SfM (with the mis-registration filter) and alignment
with both stills and with none (and, with --weak-wrist, with the fixed still and a featureless
wrist still). Reports SfM registration, frames dropped as mis-registered,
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
from PIL import Image, ImageFilter

from bench._machine import machine_info
from services.core.geometry import sim3_error
from services.core.manifest import FrameSamplingParams, parse_manifest
from services.reconstruction.align import align_scene_to_robot
from services.reconstruction.align.gates import cross_check_uncertainty
from services.reconstruction.align.surface import PosedRobotSurface
from services.reconstruction.evaluation import (
    camera_pairs,
    fit_truth_robustly,
    per_frame_camera_errors,
    summarise_camera_errors,
)
from services.reconstruction.frames import frame_times, sample_frames
from services.reconstruction.sfm import SfmParams, run_sfm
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
    # A phone: drifting exposure and white balance, sensor noise and H.264 at a phone bitrate.
    "drift_noise_bitrate": Photometric(
        exposure_drift=2.0,
        white_balance_drift=0.06,
        sensor_noise=3.0,
        video_bitrate_kbps=1200,
        still_jpeg_quality=70,
    ),
    "rolling_shutter": Photometric(rolling_shutter_ms=30.0),
    "brick_tiles": Photometric(wall_material="brick", table_material="tiles"),
    "plain_table": Photometric(table_material="plain"),
}
# The acceptance bounds (mm, degrees, percent scale).
TEXTURED_BOUND = (3.0, 0.3, 0.3)
PLAIN_BOUND = (5.0, 0.5, 0.5)
# The final (anchored) estimate's acceptance since issue 3, either skin.
FINAL_BOUND = (5.0, 0.5, 0.5)


# The priority when a sweep cannot run every case: these variants first (variant-outer
# order, so a cut-short sweep still covers both robots and both skins).
PRIORITY = ("classic", "shadows_specular", "drift_noise_bitrate", "brick_tiles")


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


def outcome(success: bool, error: dict | None, bound) -> str:
    """within (succeeded inside the bound), outside (succeeded outside it: a defect), refused
    (a gate failed or there was no estimate)."""
    if not success or error is None:
        return "refused"
    return "within" if within(error, bound) else "outside"


def disagreement(result, reach_m: float) -> dict | None:
    """Robot appearance vs anchoring (the cross-check the disagreement gates judge), the
    robot estimate's bootstrap spread and the uncertainty the gates judged it by
    (cross_check_uncertainty over the posed robot's reach)."""
    if result.disagreement is None:
        return None
    spread = None if result.robot is None else result.robot.spread
    return result.disagreement.to_dict() | {
        "robot_spread": spread,
        "robot_uncertainty": cross_check_uncertainty(spread, reach_m),
        "robot_reach_m": reach_m,
    }


def run_case(example, robot, textured, variant, seed, args, work: Path) -> dict:
    started = t0 = time.perf_counter()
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
    sfm = run_sfm(
        work / "frames", work / "sfm", intrinsics=manifest.cameras.capture.intrinsics,
        frame_times=frame_times(sampling.frames),
        params=SfmParams(retry_peak_threshold=args.sfm_retry_peak_threshold),
    )  # fmt: skip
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
        "rolling_shutter": report.rolling_shutter,
        "retry": report.retry,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    if not sfm.success:
        return out
    pairs = camera_pairs(sfm, ground_truth, source_index)
    fit = fit_truth_robustly(pairs)
    truth = fit.robot_base_from_sfm
    out["truth_fit"] = {k: v for k, v in fit.to_dict().items() if k != "robot_base_from_sfm"}
    surface = PosedRobotSurface.from_manifest(manifest)
    points = surface.sample(2000, np.random.default_rng(0))
    t0 = time.perf_counter()
    both = align_scene_to_robot(
        sfm, manifest, {"fixed": capture.fixed_image, "wrist": capture.wrist_image}
    )
    out["align_both_s"] = round(time.perf_counter() - t0, 2)
    t0 = time.perf_counter()
    none = align_scene_to_robot(sfm, manifest, {})
    out["align_none_s"] = round(time.perf_counter() - t0, 2)
    weak = None
    if args.weak_wrist:
        # Issue 16's acceptance: a good fixed still and a featureless wrist still (the wrist
        # camera's view blurred away, as bench/align.py does): within the bound (fixed still +
        # robot model) or refused with the wrist still's own reason.
        blurred = work / "wrist_featureless.png"
        Image.open(capture.wrist_image).filter(ImageFilter.GaussianBlur(12)).save(blurred)
        t0 = time.perf_counter()
        weak = align_scene_to_robot(sfm, manifest, {"fixed": capture.fixed_image, "wrist": blurred})
        out["align_weak_wrist_s"] = round(time.perf_counter() - t0, 2)
    bound = TEXTURED_BOUND if textured else PLAIN_BOUND
    robot_no_stills = estimate_errors(none.robot_base_from_sfm, truth, pairs, points)
    final = estimate_errors(both.robot_base_from_sfm, truth, pairs, points)
    robot_both = estimate_errors(
        both.robot.robot_base_from_sfm if both.robot else None, truth, pairs, points
    )
    out["alignment"] = {
        "status": both.status,
        "method": both.method,
        "reason": both.reason,
        "failed_gates": [g.name for g in both.failed_gates],
        "final": final,
        "anchoring": estimate_errors(
            both.anchor.robot_base_from_sfm if both.anchor else None, truth, pairs, points
        ),
        "robot_appearance": robot_both,
        "disagreement": disagreement(both, surface.reach_m),
        "no_stills_failed_gates": [g.name for g in none.failed_gates],
        "no_stills_status": none.status,
        "no_stills_reason": none.reason,
        "robot_appearance_no_stills": robot_no_stills,
        "robot_points": both.robot.robot_points if both.robot else None,
        # What the no-stills gates judged: the robot estimate's points, spread and start.
        "no_stills_robot": None
        if none.robot is None
        else {
            "success": none.robot.success,
            "initial_source": none.robot.initial_source,
            "robot_points": none.robot.robot_points,
            "spread": none.robot.spread,
            "uncertainty": cross_check_uncertainty(none.robot.spread, surface.reach_m),
            "residual_rms_mm": None
            if none.robot.residual_rms_m is None
            else 1000.0 * none.robot.residual_rms_m,
            "inlier_ratio": none.robot.inlier_ratio,
            "mask_agreement_iou": none.robot.mask_agreement_iou,
        },
    }
    if weak is not None:
        out["alignment"]["weak_wrist"] = {
            "status": weak.status,
            "method": weak.method,
            "reason": weak.reason,
            "failed_gates": [g.name for g in weak.failed_gates],
            "initial_source": weak.robot.initial_source if weak.robot else None,
            "error": estimate_errors(weak.robot_base_from_sfm, truth, pairs, points),
            # A refusal must carry the wrist still's own reason ("wrist still: only ...").
            "names_the_wrist_still": "wrist still" in weak.reason,
        }
    # None: refused (a gate failed or no estimate), the other acceptable outcome.
    out["no_stills_within_bound"] = within(robot_no_stills, bound) if none.success else None
    # Each estimate against its class's bound: the anchored (final) one, robot appearance
    # with the stills there (judged on its own, whether or not the job used it) and the
    # no-stills job's answer.
    out["outcomes"] = {
        "final": outcome(both.success, final, FINAL_BOUND),
        "robot_appearance": "refused"
        if robot_both is None or not both.robot.success
        else ("within" if within(robot_both, bound) else "outside"),
        "no_stills": outcome(none.success, robot_no_stills, bound),
    }
    if weak is not None:
        out["outcomes"]["weak_wrist"] = outcome(
            weak.success, out["alignment"]["weak_wrist"]["error"], FINAL_BOUND
        )
    out["case_s"] = round(time.perf_counter() - started, 1)
    return out


# Gates that refuse with the measured numbers and an action (issue 16 item 5); a refusal with
# none of them failed, or telling the user the robot is not in view (every sweep capture films
# it in every frame), hides the real cause.
NOT_IN_VIEW = "not in view"


def acceptance_violations(case: dict) -> list[str]:
    """What one swept case (a `cases` entry of the JSON) breaks of issue 16's acceptance, [] when
    nothing: SfM succeeded; the anchored (final, both stills) estimate succeeded within
    FINAL_BOUND; on a textured arm the robot-appearance estimate, beside the stills and without
    them, within TEXTURED_BOUND; on a plain arm the no-stills job within PLAIN_BOUND or refused by
    a named gate with a reason that is not "robot not in view"."""
    result = case["result"]
    if not result["sfm"]["success"]:
        return [f"sfm failed: {result['sfm']['reason']}"]
    align, outcomes = result["alignment"], result["outcomes"]
    violations = []
    if outcomes["final"] != "within":
        violations.append(
            f"anchored estimate {outcomes['final']}: {triple(align['final'])} "
            f"({align['status']}: {align['reason']})"
        )
    if case["textured"]:
        for name, key in (("robot_appearance", "robot_appearance"),
                          ("no_stills", "robot_appearance_no_stills")):  # fmt: skip
            if outcomes[name] != "within":
                violations.append(
                    f"textured {name} {outcomes[name]}: {triple(align[key])} "
                    f"(bound {TEXTURED_BOUND})"
                )
    elif outcomes["no_stills"] == "outside":
        violations.append(
            f"plain no-stills job succeeded outside {PLAIN_BOUND}: "
            f"{triple(align['robot_appearance_no_stills'])}"
        )
    elif outcomes["no_stills"] == "refused":
        reason = align["no_stills_reason"] or ""
        if not align["no_stills_failed_gates"] and align["no_stills_status"] != "no_estimate":
            violations.append(f"plain no-stills job refused without a failed gate: {reason!r}")
        if not reason or NOT_IN_VIEW in reason:
            violations.append(f"plain no-stills job refused without the real reason: {reason!r}")
    return violations


def label(case: dict) -> str:
    skin = "textured" if case["textured"] else "plain"
    return f"{case['robot']}-{skin}-{case['variant']}-s{case['seed']}"


def run_of(case: dict, shards: list[dict]) -> dict | None:
    """The run (shard) that measured a case: its JSON, timestamp and load at its start and
    end; None when no shard's config covers the case."""
    skin = "textured" if case["textured"] else "plain"
    for shard in shards:
        config = shard["config"]
        if (
            case["robot"] in config["robots"].split(",")
            and skin in config["skins"].split(",")
            and case["variant"] in config["variants"].split(",")
            and str(case["seed"]) in config["seeds"].split(",")
        ):
            return {
                "out": shard["out"],
                "timestamp": shard["timestamp"],
                "load_average_at_start": shard["machine"]["load_average_at_start"],
                "load_average_at_end": shard["load_average_at_end"],
            }
    return None


def swept_case(robot: str, skin: str, variant: str, seed: int, args, work: Path) -> dict:
    """One case of the sweep (run_case under its labels): what the JSON's `cases` hold and
    acceptance_violations judges. skin: "textured" or "plain"; work: a scratch folder."""
    textured = skin == "textured"
    return {
        "robot": robot,
        "textured": textured,
        "variant": variant,
        "options": VARIANTS[variant].changed(),
        "seed": seed,
        "result": run_case(args.example, robot, textured, variant, seed, args, work),
    }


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


def triple(error: dict | None) -> str:
    if error is None:
        return "-"
    return (
        f"{error['translation_mm']:.1f} / {error['rotation_deg']:.2f} / "
        f"{error['scale_error_percent']:.2f}"
    )


def markdown(cases: list[dict]) -> str:
    """The README table: per case the anchored (final with both stills), robot-appearance
    (with the stills) and no-stills estimates (mm / deg / % scale) and their outcomes, beside
    how far SfM's own cameras stand from the best similarity to the truth (median mm / deg:
    no SIM(3) estimate can be closer than the model's own bending)."""
    lines = [
        "| robot | skin | variant | seed | SfM reg. / dropped | SfM vs truth | anchored (final) | "
        "robot appearance | no stills | no-stills job | fixed + featureless wrist |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cases:
        r = c["result"]
        a = r.get("alignment") or {}
        o = r.get("outcomes") or {}
        reason = a.get("no_stills_failed_gates") or []
        job = o.get("no_stills", "sfm failed")
        if job == "refused":
            job += f" ({', '.join(reason) or a.get('no_stills_status')})"
        lines.append(
            f"| {c['robot']} | {'textured' if c['textured'] else 'plain'} | {c['variant']} | "
            f"{c['seed']} | {r['sfm']['registered']}/{r['sfm']['frames']} / "
            f"{r['sfm']['misregistered']} | {self_fit(r)} | "
            f"{triple(a.get('final'))} ({o.get('final', '-')}) | "
            f"{triple(a.get('robot_appearance'))} ({cross_check_cell(c, o)}) | "
            f"{triple(a.get('robot_appearance_no_stills'))} | {job} | {weak_cell(a, o)} |"
        )
    return "\n".join(lines)


def self_fit(result: dict) -> str:
    """The truth fit's inlier cameras: median position / angle error (mm / deg)."""
    cams = (result.get("truth_fit") or {}).get("inlier_cameras")
    return "-" if not cams else f"{cams['median_mm']:.1f} / {cams['median_deg']:.2f}"


def cross_check_cell(case: dict, outcomes: dict) -> str:
    """The robot-appearance estimate beside the stills: on a plain arm only the cross-check
    (the issue bounds it only without stills; the JSON keeps its outcome against the bound)."""
    outcome = outcomes.get("robot_appearance", "-")
    return outcome if case["textured"] else f"cross-check, {outcome}"


def weak_cell(align: dict, outcomes: dict) -> str:
    """The fixed still + featureless wrist still alignment (--weak-wrist): its error and
    outcome, the failed gates when refused; '-' when not run."""
    weak = align.get("weak_wrist")
    if weak is None:
        return "-"
    cell = f"{triple(weak['error'])} ({outcomes.get('weak_wrist', '-')}"
    if weak["failed_gates"]:
        cell += f": {', '.join(weak['failed_gates'])}"
    return cell + ")"


def write(args, machine: dict, cases: list[dict]) -> dict:
    """Write the JSON (after every case, so a partial sweep keeps what it measured); the
    summary."""
    no_stills = [c["result"].get("no_stills_within_bound") for c in cases]
    counts: dict = {}
    for c in cases:
        skin = "textured" if c["textured"] else "plain"
        for name, result in c["result"].get("outcomes", {}).items():
            bucket = counts.setdefault(skin, {}).setdefault(
                name, {"within": 0, "refused": 0, "outside": 0}
            )
            bucket[result] += 1
    summary = {
        "outcomes": counts,
        "cases": len(cases),
        "misregistered_frames": sum(c["result"]["sfm"]["misregistered"] for c in cases),
        "truth_fit_outliers": sum(
            c["result"].get("truth_fit", {}).get("outliers", 0) for c in cases
        ),
        "no_stills_within_bound": sum(v is True for v in no_stills),
        "no_stills_outside_bound": sum(v is False for v in no_stills),
        "no_stills_refused": sum(v is None for v in no_stills),
        # issue 16's acceptance per case (acceptance_violations); {} when every case meets it.
        "acceptance_violations": {
            label(c): found for c in cases if (found := acceptance_violations(c))
        },
    }
    data = {
        "benchmark": "fidelity",
        "timestamp": datetime.now(UTC).isoformat(),
        "machine": machine,
        "load_average_at_end": os.getloadavg(),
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


def build_parser() -> argparse.ArgumentParser:
    """The sweep's options; `build_parser().parse_args([])` gives the defaults run_case takes
    (tests/e2e/test_e2e_fidelity_sweep.py)."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "fidelity.json")
    parser.add_argument("--example", default="block_into_bowl")
    parser.add_argument("--robots", default="xarm7,panda")
    parser.add_argument("--skins", default="textured,plain")
    parser.add_argument("--variants", default=",".join(PRIORITY))
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--frames", type=int, default=120, help="video frames (30 fps)")
    parser.add_argument("--sampled", type=int, default=48, help="frames ingest keeps")
    # The held-out captures were 640x480 (ingest keeps up to 1600 px). At 480x360 the
    # robot gives ~900 SfM points instead of ~1,500 and their depth noise alone leaves a
    # robot-appearance fit 0.25-0.48 % off in scale even from the true cameras (README,
    # "Twin fidelity sweep", run 5).
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument(
        "--weak-wrist",
        action="store_true",
        help="also align with the fixed still and a featureless (blurred) wrist still",
    )
    parser.add_argument(
        "--sfm-retry-peak-threshold", type=float, default=None,
        help="SfmParams.retry_peak_threshold: frames left unregistered send SfM over the "
        "frames again with SIFT at this peak threshold (more features)",
    )  # fmt: skip
    parser.add_argument(
        "--merge", nargs="+", type=Path, help="combine these shards' JSON into --out instead"
    )
    return parser


def main() -> None:
    args = build_parser().parse_args()
    if args.merge:
        shards = [json.loads(path.read_text()) for path in args.merge]
        machine = shards[0]["machine"]
        args.shards = []
        cases = []
        for path, shard in zip(args.merge, shards, strict=True):
            # A merged JSON brings its own shards, so every run keeps its load.
            runs = shard["config"].get("shards") or [
                {"out": str(path), "config": shard["config"], "machine": shard["machine"],
                 "load_average_at_end": shard["load_average_at_end"],
                 "timestamp": shard["timestamp"]}
            ]  # fmt: skip
            args.shards += runs
            for case in shard["cases"]:
                cases.append(case if "run" in case else case | {"run": run_of(case, runs)})
        print(json.dumps(write(args, machine, cases), indent=2))
        print(markdown(cases))
        return
    machine = machine_info()
    cases = []
    for variant in args.variants.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            for robot in args.robots.split(","):
                for skin in args.skins.split(","):
                    load = os.getloadavg()
                    with tempfile.TemporaryDirectory(prefix="dream-bench-fidelity-") as tmp:
                        case = swept_case(robot, skin, variant, seed, args, Path(tmp))
                    case["run"] = {
                        "out": str(args.out),
                        "timestamp": datetime.now(UTC).isoformat(),
                        "load_average_at_start": load,
                        "load_average_at_end": os.getloadavg(),
                    }
                    cases.append(case)
                    print(row(case), acceptance_violations(case) or "meets acceptance", flush=True)
                    summary = write(args, machine, cases)
    summary = write(args, machine, cases)
    print(json.dumps(summary, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
