"""Adapters of the reconstruction stages (queue `reconstruction`); each downloads its inputs,
calls services.reconstruction.run and uploads what it wrote. `reconstruct`: SfM, its gates, an
alignment check, splat training -> jobs/{job}/reconstruct/0/{sfm/, splat/}. `align`: SIM(3) to
the robot base frame, gated, baked into the model and the splat -> jobs/{job}/align/0/.
`decompose`: robot-free background, per-link robot splats, object splats ->
jobs/{job}/decompose/0/. A failed gate (QualityGates) fails the job with the measured value and
the threshold before any planning or rendering starts."""

from __future__ import annotations

import json
from pathlib import Path

from services.core.errors import StageError
from services.core.scene import SceneDescription
from services.reconstruction import run as reconstruction
from services.reconstruction.frames import frame_times
from services.reconstruction.sfm import load_sfm_result
from services.reconstruction.splat import SplatTrainParams
from services.workers.registry import ShardContext, ShardOutcome, register_stage
from services.workers.submission import still_key


@register_stage("reconstruct", "pycolmap SfM + Gaussian-splat training on the ingested frames")
def run_reconstruct(ctx: ShardContext) -> ShardOutcome:
    frames = ctx.workdir / "frames"
    n = ctx.download_prefix(ctx.input_prefix("ingest") + "frames/", frames)
    if n == 0:
        raise StageError("reconstruct: ingest left no frames")
    out = ctx.workdir / "out"
    inputs = reconstruction.ReconstructInputs(
        frames,
        ctx.manifest,
        out,
        _download_stills(ctx, ctx.workdir / "stills"),
        frame_times=_frame_times(ctx),
    )
    params = reconstruction.ReconstructParams(
        SplatTrainParams.preset(ctx.manifest.generation.splat_preset)
    )
    result = reconstruction.run_reconstruct(inputs, params, progress=ctx.progress)
    if not result.success:
        raise StageError(result.reason)
    ctx.store.delete_prefix(ctx.key() + "/")
    return ShardOutcome(artifacts=ctx.upload_dir(out), metrics=result.metrics)


@register_stage("align", "SIM(3) to the robot base frame: anchoring + robot appearance, gated")
def run_align(ctx: ShardContext) -> ShardOutcome:
    work = ctx.workdir
    ctx.download_prefix(ctx.input_prefix("reconstruct"), work / "rec")
    ctx.download_prefix(ctx.input_prefix("ingest") + "frames/", work / "frames")
    inputs = reconstruction.AlignInputs(
        sfm=load_sfm_result(work / "rec" / "sfm", work / "frames"),
        splat_ply=work / "rec" / "splat" / "splat.ply",
        manifest=ctx.manifest,
        out_dir=work / "out",
        stills=_download_stills(ctx, work / "stills"),
    )
    result = reconstruction.run_align(inputs, progress=ctx.progress)
    if not result.success:
        raise StageError(result.reason)
    ctx.store.delete_prefix(ctx.key() + "/")
    return ShardOutcome(artifacts=ctx.upload_dir(inputs.out_dir), metrics=result.metrics)


@register_stage("decompose", "robot-free background, per-link robot splats, object splats")
def run_decompose(ctx: ShardContext) -> ShardOutcome:
    work = ctx.workdir
    ply = work / "splat_robot.ply"
    ctx.store.get_file(ctx.input_prefix("align") + "splat_robot.ply", ply)
    scene = SceneDescription.model_validate_json(
        ctx.store.get_bytes(ctx.input_prefix("taskspec") + "scene.json")
    )
    stills = _download_stills(ctx, work / "stills", kinds=("fixed",))
    inputs = reconstruction.DecomposeInputs(
        ply, scene, ctx.manifest, work / "out", fixed_still=stills.get("fixed")
    )
    result = reconstruction.run_decompose(inputs, progress=ctx.progress)
    if not result.success:
        raise StageError(result.reason)
    ctx.store.delete_prefix(ctx.key() + "/")
    return ShardOutcome(artifacts=ctx.upload_dir(inputs.out_dir), metrics=result.metrics)


def _download_stills(
    ctx: ShardContext, into: Path, kinds: tuple[str, ...] = ("fixed", "wrist")
) -> dict[str, Path]:
    """The job's deployment-camera stills, {"fixed": path, "wrist": path}, those uploaded."""
    stills = {}
    for kind in kinds:
        key = still_key(ctx.job_id, f"{kind}_still")
        if ctx.store.exists(key):
            path = into / f"{kind}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            ctx.store.get_file(key, path)
            stills[kind] = path
    return stills


def _frame_times(ctx: ShardContext) -> dict[str, float] | None:
    """The sampled frames' times (ingest's frames.json), for SfM's rolling-shutter
    refinement; None when ingest wrote no times."""
    key = ctx.input_prefix("ingest") + "frames.json"
    if not ctx.store.exists(key):
        return None
    report = json.loads(ctx.store.get_bytes(key))
    return frame_times(report.get("frames", []))
