"""Adapters of the reconstruction stages (queue `reconstruction`). `reconstruct`: pycolmap
SfM on the ingested frames (the manifest's capture intrinsics when declared), its quality
gates, an alignment check (the same one `align` runs), then Gaussian-splat training ->
jobs/{job}/reconstruct/0/{sfm/, splat/}. `align`: SIM(3) to the robot base frame by
deployment-camera anchoring and by the robot's appearance, gated, then baked into the
model and the splat -> jobs/{job}/align/0/. `decompose`: robot-free background, per-link
robot splats, object splats -> jobs/{job}/decompose/0/. A failed gate fails the job with the
measured value and the threshold before any planning or rendering starts."""

from __future__ import annotations

import json
from pathlib import Path

from services.core.errors import StageError
from services.workers.registry import ShardContext, ShardOutcome, register_stage

# Below this the splat cannot render the workspace recognisably (a capture that failed).
MIN_SPLAT_PSNR_DB = 18.0


def _gate_message(gates) -> str:
    return "; ".join(g.message for g in gates if not g.passed)


@register_stage("reconstruct", "pycolmap SfM + Gaussian-splat training on the ingested frames")
def run_reconstruct(ctx: ShardContext) -> ShardOutcome:
    import torch

    from services.reconstruction.gates import QualityGates, check_reconstruction_gates
    from services.reconstruction.robot_align import align_scene_to_robot
    from services.reconstruction.sfm import run_sfm
    from services.reconstruction.splat_train import SplatTrainParams, save_splats, train_from_colmap

    torch.set_num_threads(1)
    frames = ctx.workdir / "frames"
    n = ctx.download_prefix(ctx.input_prefix("ingest") + "frames/", frames)
    if n == 0:
        raise StageError("reconstruct: ingest left no frames")
    out = ctx.workdir / "out"
    capture_camera = ctx.manifest.cameras.capture
    intrinsics = capture_camera.intrinsics if capture_camera is not None else None
    given = "given" if intrinsics is not None else "estimated"
    ctx.progress(0.05, f"SfM on {n} frames (capture intrinsics {given})")
    sfm = run_sfm(frames, out / "sfm", intrinsics=intrinsics)
    if not sfm.success:
        raise StageError(f"reconstruction failed: {sfm.reason}")
    gates = check_reconstruction_gates(QualityGates(), sfm=sfm.report)
    if any(not g.passed for g in gates):
        raise StageError(f"reconstruction quality gate failed: {_gate_message(gates)}")
    ctx.progress(0.25, f"SfM: {sfm.report.registered}/{sfm.report.frames} registered")
    # Alignment needs only the SfM model: check it now, so a capture that cannot be aligned
    # (robot out of view, stills that do not fit) fails in seconds, not after splat training.
    # `align` re-runs the same deterministic alignment and writes its artifacts.
    stills = _download_stills(ctx, ctx.workdir / "stills")
    preflight = align_scene_to_robot(sfm, ctx.manifest, stills)
    if not preflight.success:
        raise StageError(f"alignment failed (checked before splat training): {preflight.reason}")
    ctx.progress(0.3, f"alignment check passed ({preflight.method}); training the splat")
    params = SplatTrainParams.preset(ctx.manifest.generation.splat_preset)

    def progress(iteration: int, loss: float, psnr: float | None) -> None:
        frac = 0.3 + 0.69 * iteration / max(params.iterations, 1)
        text = f"splat iteration {iteration}/{params.iterations}"
        ctx.progress(frac, text + (f", PSNR {psnr:.1f} dB" if psnr is not None else ""))

    result = train_from_colmap(sfm.load_model(), frames, params, progress=progress)
    if not result.success:
        raise StageError(f"splat training failed: {result.reason}")
    if result.heldout_psnr is not None and result.heldout_psnr < MIN_SPLAT_PSNR_DB:
        raise StageError(
            f"reconstruction quality gate failed: splat held-out PSNR "
            f"{result.heldout_psnr:.1f} dB < {MIN_SPLAT_PSNR_DB:.1f} dB: the capture does not "
            "explain unseen views; film more slowly with more overlap"
        )
    save_splats(result, out / "splat")
    ctx.store.delete_prefix(ctx.key() + "/")
    artifacts = ctx.upload_dir(out)
    return ShardOutcome(
        artifacts=artifacts,
        metrics={
            "sfm": sfm.report.to_dict(),
            "gates": [g.to_dict() for g in gates],
            "alignment_check": {
                "method": preflight.method,
                "reason": preflight.reason,
                "seconds": preflight.timings_s.get("total_s"),
            },
            "splat": {
                "gaussians": result.n_gaussians,
                "iterations": result.iterations,
                "heldout_psnr": result.heldout_psnr,
                "train_psnr": result.train_psnr,
                "seconds": result.seconds,
            },
        },
    )


@register_stage("align", "SIM(3) to the robot base frame: anchoring + robot appearance, gated")
def run_align(ctx: ShardContext) -> ShardOutcome:
    import torch

    from services.core.geometry import Sim3
    from services.reconstruction.decompose import bake_alignment
    from services.reconstruction.robot_align import align_scene_to_robot, write_aligned_model
    from services.reconstruction.sfm import SfmResult
    from services.renderer import read_ply, write_ply

    torch.set_num_threads(1)
    work = ctx.workdir
    ctx.download_prefix(ctx.input_prefix("reconstruct"), work / "rec")
    ctx.download_prefix(ctx.input_prefix("ingest") + "frames/", work / "frames")
    stills = _download_stills(ctx, work / "stills")
    sfm_json = json.loads((work / "rec" / "sfm" / "sfm_report.json").read_text())
    sfm = _sfm_result_from(SfmResult, sfm_json, work / "rec" / "sfm", work / "frames")
    out = work / "out"
    ctx.progress(0.1, f"aligning ({', '.join(stills) or 'no'} stills)")
    result = align_scene_to_robot(sfm, ctx.manifest, stills, out_dir=out)
    if not result.success:
        raise StageError(f"alignment failed: {result.reason}")
    sim3: Sim3 = result.robot_base_from_sfm
    write_aligned_model(sfm.model_path, sim3, out / "model_robot")
    splat = read_ply(work / "rec" / "splat" / "splat.ply")
    write_ply(bake_alignment(splat, sim3), out / "splat_robot.ply")
    ctx.store.delete_prefix(ctx.key() + "/")
    artifacts = ctx.upload_dir(out)
    return ShardOutcome(artifacts=artifacts, metrics=result.to_dict())


def _download_stills(ctx: ShardContext, into: Path) -> dict[str, Path]:
    """The job's deployment-camera stills, {"fixed": path, "wrist": path}, those uploaded."""
    from services.workers.submission import still_key

    stills = {}
    for name, kind in (("fixed_still", "fixed"), ("wrist_still", "wrist")):
        key = still_key(ctx.upload_key, name)
        if ctx.store.exists(key):
            path = into / f"{kind}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            ctx.store.get_file(key, path)
            stills[kind] = path
    return stills


def _sfm_result_from(cls, data: dict, sfm_dir: Path, frames: Path):
    """Rebuild run_sfm's result from its files in another worker's scratch directory."""
    from services.reconstruction.sfm import SfmReport

    models = sorted((sfm_dir / "sparse").iterdir()) if (sfm_dir / "sparse").is_dir() else []
    model = Path(data["model_path"]).name if data.get("model_path") else None
    return cls(
        success=data["success"],
        status=data["status"],
        reason=data["reason"],
        report=SfmReport(**data["report"]),
        out_dir=sfm_dir,
        database_path=sfm_dir / "database.db",
        model_path=(sfm_dir / "sparse" / model) if model else (models[0] if models else None),
        image_dir=frames,
        image_names=tuple(data.get("image_names", ())),
    )


# A decomposed background may keep at most this share of Gaussians near the posed robot.
MAX_NEAR_ROBOT_FRACTION = 0.01


@register_stage("decompose", "robot-free background, per-link robot splats, object splats")
def run_decompose(ctx: ShardContext) -> ShardOutcome:
    import torch

    from services.core.scene import SceneDescription
    from services.reconstruction.decompose import decompose_scene, save_decomposition
    from services.renderer import read_ply
    from services.robots import get_robot

    torch.set_num_threads(1)
    work = ctx.workdir
    ply = work / "splat_robot.ply"
    ctx.store.get_file(ctx.input_prefix("align") + "splat_robot.ply", ply)
    scene = SceneDescription.model_validate_json(
        ctx.store.get_bytes(ctx.input_prefix("taskspec") + "scene.json")
    )
    robot = get_robot(scene.robot.name)
    result = decompose_scene(
        read_ply(ply), robot, ctx.manifest.robot.capture_joint_positions, scene
    )
    stats = result.stats
    near = stats.background_near_robot_fraction
    if near > MAX_NEAR_ROBOT_FRACTION:
        raise StageError(
            f"decomposition quality gate failed: {near:.1%} of the background lies within 1 cm "
            f"of the robot (limit {MAX_NEAR_ROBOT_FRACTION:.0%}): the alignment is off"
        )
    out = work / "out"
    save_decomposition(result, out)
    ctx.progress(0.8, "rendering the fixed camera at the capture viewpoint")
    view_psnr = _capture_view_psnr(ctx, result.scene_splats(), out, robot)
    ctx.store.delete_prefix(ctx.key() + "/")
    artifacts = ctx.upload_dir(out)
    return ShardOutcome(
        artifacts=artifacts,
        metrics={
            "background": stats.background,
            "near_robot_fraction": near,
            "link_sources": dict(result.link_sources),
            "capture_view_psnr_db": view_psnr,
            "stats": stats.to_dict(),
        },
    )


def _capture_view_psnr(ctx: ShardContext, splats, assets: Path, robot) -> float | None:
    """PSNR (dB) of the decomposed scene rendered from the fixed camera at the capture joints
    against the uploaded fixed still (decompose.render_capture_view), or None when the job has
    no still. Writes capture_view.png into assets."""
    import numpy as np
    from PIL import Image

    from services.reconstruction.decompose import render_capture_view
    from services.workers.submission import still_key

    key = still_key(ctx.upload_key, "fixed_still")
    if not ctx.store.exists(key):
        return None
    still_path = ctx.workdir / "fixed_still.png"
    ctx.store.get_file(key, still_path)
    still = np.asarray(Image.open(still_path).convert("RGB"))
    psnr, front = render_capture_view(splats, robot, ctx.manifest, still)
    Image.fromarray(front).save(assets / "capture_view.png")
    return psnr
