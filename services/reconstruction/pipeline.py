"""The reconstruction half of a job in one call, outside the DAG: frames from the video, SfM,
splat training, SIM(3) alignment (stills next to the video when present), decomposition,
with every gate; `dream reconstruct` runs it and, given a synthetic capture's ground truth,
reports the alignment error against it. Robot base frame, meters."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from services.core.geometry import Sim3, invert_rigid, sim3_error, sim3_from_camera_pairs


def truth_from_camera_poses(sfm, ground_truth: dict, source_index: dict[str, int]) -> Sim3:
    """robot_base_from_sfm fitted to every registered frame's SfM pose vs its true pose
    (ground_truth.json of `dream capture synth`; source_index: frame file -> video frame)."""
    model = sfm.load_model()
    in_sfm, in_robot = [], []
    for image in model.images.values():
        if image.has_pose and image.name in source_index:
            cam_from_sfm = np.eye(4)
            cam_from_sfm[:3, :] = image.cam_from_world().matrix()
            in_sfm.append(invert_rigid(cam_from_sfm))
            frame = ground_truth["frames"][source_index[image.name]]
            in_robot.append(np.array(frame["robot_base_from_camera"]))
    return sim3_from_camera_pairs(np.stack(in_sfm), np.stack(in_robot))


def reconstruct_main(
    video: Path,
    manifest_path: Path,
    out: Path,
    *,
    ground_truth: Path | None = None,
    splat_preset: str = "demo",
    fixed_still: Path | None = None,
    wrist_still: Path | None = None,
) -> int:
    """`dream reconstruct`: writes out/{frames, sfm, splat, align, assets, report.json}
    (SfM with the manifest's capture intrinsics when it declares them, then alignment, then
    splat training and decomposition).
    Exit 0 when every gate passed, 1 when one failed (report.json says which), 2 on bad
    input."""
    import torch

    from services.core.errors import DreamError
    from services.core.manifest import parse_manifest
    from services.reconstruction.decompose import (
        bake_alignment,
        decompose_scene,
        save_decomposition,
    )
    from services.reconstruction.frames import ingest_video
    from services.reconstruction.gates import QualityGates, check_reconstruction_gates
    from services.reconstruction.robot_align import align_scene_to_robot, write_aligned_model
    from services.reconstruction.sfm import run_sfm
    from services.reconstruction.splat_train import (
        SplatTrainParams,
        save_splats,
        train_from_colmap,
    )
    from services.renderer import write_ply
    from services.robots import get_robot
    from services.scene.compose import compose_scene

    torch.set_num_threads(1)
    out = Path(out)
    report: dict[str, Any] = {"video": str(video)}
    timings: dict[str, float] = {}

    def done(code: int, why: str = "") -> int:
        report["timings_s"] = timings
        if why:
            report["failure"] = why
            print(f"reconstruct: {why}", file=sys.stderr)
        (out / "report.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
        print(json.dumps({k: v for k, v in report.items() if k != "video"}, indent=2, default=str))
        return code

    try:
        manifest = parse_manifest(Path(manifest_path).read_text())
        out.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        frames = ingest_video(video, out / "frames", manifest.generation.ingest)
        timings["ingest"] = time.perf_counter() - t
    except (DreamError, OSError) as exc:
        print(f"reconstruct: {exc}", file=sys.stderr)
        return 2
    t = time.perf_counter()
    capture_camera = manifest.cameras.capture
    sfm = run_sfm(
        out / "frames",
        out / "sfm",
        intrinsics=capture_camera.intrinsics if capture_camera is not None else None,
    )
    timings["sfm"] = time.perf_counter() - t
    report["sfm"] = sfm.report.to_dict()
    if not sfm.success:
        return done(1, sfm.reason)
    gates = check_reconstruction_gates(QualityGates(), sfm=sfm.report)
    report["sfm_gates"] = [g.to_dict() for g in gates]
    if any(not g.passed for g in gates):
        return done(1, "; ".join(g.message for g in gates if not g.passed))
    stills = {
        kind: path
        for kind, given, name in (
            ("fixed", fixed_still, "fixed_camera.png"),
            ("wrist", wrist_still, "wrist_camera.png"),
        )
        if (path := given or Path(video).parent / name).is_file()
    }
    t = time.perf_counter()
    alignment = align_scene_to_robot(sfm, manifest, stills, out_dir=out / "align")
    timings["align"] = time.perf_counter() - t
    report["alignment"] = alignment.to_dict()
    if ground_truth is not None:
        truth = truth_from_camera_poses(
            sfm,
            json.loads(Path(ground_truth).read_text()),
            {f.file: f.source_frame_index for f in frames.report.frames},
        )
        errors = {}
        for name, estimate in (
            ("final", alignment.robot_base_from_sfm),
            ("anchoring", getattr(alignment.anchor, "robot_base_from_sfm", None)),
            ("robot_appearance", getattr(alignment.robot, "robot_base_from_sfm", None)),
        ):
            if estimate is not None:
                errors[name] = sim3_error(estimate, truth).__dict__
        report["error_vs_ground_truth"] = errors
    if not alignment.success:
        return done(1, alignment.reason)
    # Splat training only once the alignment passed: a failure costs seconds, not minutes.
    t = time.perf_counter()
    splat = train_from_colmap(
        sfm.load_model(), out / "frames", SplatTrainParams.preset(splat_preset)
    )
    timings["splat"] = time.perf_counter() - t
    save_splats(splat, out / "splat")
    report["splat"] = {
        "gaussians": splat.n_gaussians,
        "iterations": splat.iterations,
        "heldout_psnr": splat.heldout_psnr,
        "iterations_per_s": splat.iterations / max(splat.train_seconds, 1e-9),
    }
    sim3 = alignment.robot_base_from_sfm
    write_aligned_model(sfm.model_path, sim3, out / "align" / "model_robot")
    g_base = bake_alignment(splat.gaussians, sim3)
    write_ply(g_base, out / "align" / "splat_robot.ply")
    t = time.perf_counter()
    scene = compose_scene(manifest)
    result = decompose_scene(
        g_base, get_robot(manifest.robot.name), manifest.robot.capture_joint_positions, scene
    )
    save_decomposition(result, out / "assets")
    timings["decompose"] = time.perf_counter() - t
    report["decomposition"] = result.stats.to_dict()
    return done(0)


__all__ = ["reconstruct_main", "truth_from_camera_poses"]
