"""The reconstruction stages as plain calls on local files, one code path for the Celery
adapters, the embedded executor and `dream reconstruct`: run_reconstruct (SfM, its gates, an
alignment check, splat training, its gate), run_align and run_decompose (run_ingest, light,
lives in frames). Each returns a result saying whether its gates passed and why not."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from services.core.manifest import WorkspaceManifest
from services.core.scene import SceneDescription
from services.reconstruction.align import AlignmentResult, align_scene_to_robot, write_aligned_model
from services.reconstruction.align.gates import (
    GateResult,
    QualityGates,
    check_decomposition_gates,
    check_reconstruction_gates,
    check_splat_gates,
    failure_message,
)
from services.reconstruction.decompose import (
    DecompositionResult,
    bake_alignment,
    decompose_scene,
    render_capture_view,
    save_decomposition,
)
from services.reconstruction.sfm import SfmReport, SfmResult, run_sfm
from services.reconstruction.splat import SplatTrainParams, SplatTrainResult, save_splats
from services.reconstruction.splat.trainer import train_from_colmap
from services.renderer import read_ply, write_ply
from services.robots import get_robot

# progress(fraction of the stage done in [0, 1], what it is doing)
StageProgress = Callable[[float, str], None]


def _quiet(fraction: float, message: str) -> None:
    """The default progress: report nothing."""


# --- reconstruct -------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReconstructInputs:
    """frames_dir: the ingested frames; stills: the deployment stills uploaded
    ({"fixed": path, "wrist": path}, those that exist); out_dir receives sfm/ and splat/;
    frame_times: frame file -> seconds into the video (frames.frame_times), for SfM's
    rolling-shutter refinement (None: no refinement)."""

    frames_dir: Path
    manifest: WorkspaceManifest
    out_dir: Path
    stills: Mapping[str, Path] = field(default_factory=dict)
    frame_times: Mapping[str, float] | None = None


@dataclass(frozen=True)
class ReconstructParams:
    splat: SplatTrainParams
    gates: QualityGates = field(default_factory=QualityGates)


@dataclass(frozen=True)
class ReconstructResult:
    """success only when every gate passed; reason says which step failed and why. sfm, the
    alignment check and the splat are None when the run stopped before them."""

    success: bool
    reason: str
    sfm: SfmResult
    gates: tuple[GateResult, ...] = ()
    alignment_check: AlignmentResult | None = None
    splat: SplatTrainResult | None = None

    @property
    def metrics(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "sfm": self.sfm.report.to_dict(),
            "gates": [g.to_dict() for g in self.gates],
        }
        if self.alignment_check is not None:
            out["alignment_check"] = {
                "method": self.alignment_check.method,
                "reason": self.alignment_check.reason,
                "seconds": self.alignment_check.timings_s.get("total_s"),
            }
        if self.splat is not None:
            out["splat"] = {
                "gaussians": self.splat.n_gaussians,
                "iterations": self.splat.iterations,
                "heldout_psnr": self.splat.heldout_psnr,
                "train_psnr": self.splat.train_psnr,
                "seconds": self.splat.seconds,
            }
        return out


def run_reconstruct(
    inputs: ReconstructInputs,
    params: ReconstructParams,
    *,
    progress: StageProgress = _quiet,
) -> ReconstructResult:
    """pycolmap SfM on the frames (the manifest's capture intrinsics when declared) into
    out_dir/sfm, its gates, an alignment check (the same one run_align does: a capture that
    cannot be aligned fails in seconds, not after splat training), then splat training and
    its held-out PSNR gate -> out_dir/splat."""
    torch.set_num_threads(1)
    n = sum(1 for p in Path(inputs.frames_dir).iterdir() if p.is_file())
    capture_camera = inputs.manifest.cameras.capture
    intrinsics = capture_camera.intrinsics if capture_camera is not None else None
    given = "given" if intrinsics is not None else "estimated"
    progress(0.05, f"SfM on {n} frames (capture intrinsics {given})")
    sfm = run_sfm(
        inputs.frames_dir,
        inputs.out_dir / "sfm",
        intrinsics=intrinsics,
        frame_times=inputs.frame_times,
    )
    if not sfm.success:
        return ReconstructResult(False, f"reconstruction failed: {sfm.reason}", sfm)
    # Mis-registration first: frames dropped for it also lower the registered fraction, and
    # the user should hear the cause.
    gates = (
        misregistration_gate(params.gates, sfm.report),
        *check_reconstruction_gates(params.gates, sfm=sfm.report),
    )
    if any(not g.passed for g in gates):
        why = f"reconstruction quality gate failed: {failure_message(list(gates))}"
        return ReconstructResult(False, why, sfm, gates)
    dropped = (
        f", {sfm.report.misregistered} mis-registered dropped" if sfm.report.misregistered else ""
    )
    shutter = sfm.report.rolling_shutter or {}
    rolling = f", rolling shutter {shutter['readout_ms']:.0f} ms" if shutter.get("applied") else ""
    progress(0.25, f"SfM: {sfm.report.registered}/{sfm.report.frames} registered{dropped}{rolling}")
    # run_align re-runs the same deterministic alignment and writes its artifacts.
    preflight = align_scene_to_robot(sfm, inputs.manifest, dict(inputs.stills), gates=params.gates)
    if not preflight.success:
        why = f"alignment failed (checked before splat training): {preflight.reason}"
        return ReconstructResult(False, why, sfm, gates, preflight)
    progress(0.3, f"alignment check passed ({preflight.method}); training the splat")
    splat = _train_splat(sfm, inputs.frames_dir, params.splat, progress)
    if not splat.success:
        why = f"splat training failed: {splat.reason}"
        return ReconstructResult(False, why, sfm, gates, preflight, splat)
    splat_gates = check_splat_gates(params.gates, splat.heldout_psnr)
    if any(not g.passed for g in splat_gates):
        why = f"reconstruction quality gate failed: {failure_message(splat_gates)}"
        return ReconstructResult(False, why, sfm, gates, preflight, splat)
    save_splats(splat, inputs.out_dir / "splat")
    return ReconstructResult(True, "reconstructed", sfm, gates, preflight, splat)


def misregistration_gate(gates: QualityGates, report: SfmReport) -> GateResult:
    """Frames SfM registered off the camera's path (dropped from the model) over the frames
    it registered, at most gates.max_misregistered_fraction."""
    value = report.misregistered_fraction
    total = report.registered + report.misregistered
    passed = value <= gates.max_misregistered_fraction
    op = "<=" if passed else ">"
    message = (
        f"mis-registered frames {report.misregistered} of {total} ({100 * value:.1f} %) {op} "
        f"{100 * gates.max_misregistered_fraction:.1f} %"
    )
    if not passed:
        message += (
            ": SfM put these frames far off the camera's path, as when a repetitive texture "
            "(brick, tiles) is matched to the wrong place; film with distinctive things in "
            "view of every frame, more slowly"
        )
    return GateResult(
        "misregistered_fraction", value, gates.max_misregistered_fraction, "max", passed, message
    )


def _train_splat(
    sfm: SfmResult, frames_dir: Path, params: SplatTrainParams, progress: StageProgress
) -> SplatTrainResult:
    """Splat training on the SfM model, reporting into the last 70 % of the stage."""

    def on_iteration(iteration: int, loss: float, psnr: float | None) -> None:
        frac = 0.3 + 0.69 * iteration / max(params.iterations, 1)
        text = f"splat iteration {iteration}/{params.iterations}"
        progress(frac, text + (f", PSNR {psnr:.1f} dB" if psnr is not None else ""))

    return train_from_colmap(sfm.load_model(), frames_dir, params, progress=on_iteration)


# --- align -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AlignInputs:
    """sfm: the reconstruct step's SfM result; splat_ply: its splat (SfM frame); stills as
    for ReconstructInputs; out_dir receives alignment.json, model_robot/, splat_robot.ply."""

    sfm: SfmResult
    splat_ply: Path
    manifest: WorkspaceManifest
    out_dir: Path
    stills: Mapping[str, Path] = field(default_factory=dict)


@dataclass(frozen=True)
class AlignResult:
    """success only when every alignment gate passed. model_dir (the COLMAP model) and
    splat_ply (the splat) in the robot base frame exist only then."""

    success: bool
    reason: str
    alignment: AlignmentResult
    model_dir: Path | None = None
    splat_ply: Path | None = None

    @property
    def metrics(self) -> dict[str, Any]:
        return self.alignment.to_dict()


def run_align(
    inputs: AlignInputs, gates: QualityGates | None = None, *, progress: StageProgress = _quiet
) -> AlignResult:
    """SIM(3) to the robot base frame by deployment-camera anchoring and by the robot's
    appearance, gated (align_scene_to_robot), then baked into the COLMAP model and the
    splat."""
    torch.set_num_threads(1)
    progress(0.1, f"aligning ({', '.join(inputs.stills) or 'no'} stills)")
    out = inputs.out_dir
    alignment = align_scene_to_robot(
        inputs.sfm, inputs.manifest, dict(inputs.stills), gates=gates, out_dir=out
    )
    if not alignment.success:
        return AlignResult(False, f"alignment failed: {alignment.reason}", alignment)
    sim3 = alignment.robot_base_from_sfm
    model_dir = write_aligned_model(inputs.sfm.model_path, sim3, out / "model_robot")
    splat_ply = write_ply(bake_alignment(read_ply(inputs.splat_ply), sim3), out / "splat_robot.ply")
    return AlignResult(True, alignment.reason, alignment, model_dir, Path(splat_ply))


# --- decompose ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class DecomposeInputs:
    """splat_ply: the aligned splat (robot base frame); scene: the task's scene description;
    fixed_still: the fixed camera's still when uploaded (its capture view is then compared);
    out_dir receives the assets."""

    splat_ply: Path
    scene: SceneDescription
    manifest: WorkspaceManifest
    out_dir: Path
    fixed_still: Path | None = None


@dataclass(frozen=True)
class DecomposeResult:
    """success only when the decomposition gate passed (the assets are saved only then);
    capture_view_psnr_db: the decomposed scene from the fixed camera against its still
    (None without a still)."""

    success: bool
    reason: str
    decomposition: DecompositionResult
    gates: tuple[GateResult, ...]
    capture_view_psnr_db: float | None = None

    @property
    def metrics(self) -> dict[str, Any]:
        stats = self.decomposition.stats
        return {
            "background": stats.background,
            "near_robot_fraction": stats.background_near_robot_fraction,
            "link_sources": dict(self.decomposition.link_sources),
            "capture_view_psnr_db": self.capture_view_psnr_db,
            "stats": stats.to_dict(),
        }


def run_decompose(
    inputs: DecomposeInputs, gates: QualityGates | None = None, *, progress: StageProgress = _quiet
) -> DecomposeResult:
    """Robot-free background, per-link robot splats and object splats from the aligned splat
    (decompose_scene), gated on how much background is left near the robot, saved into
    out_dir with the fixed camera's capture view (capture_view.png) when there is a still."""
    torch.set_num_threads(1)
    gates = gates or QualityGates()
    robot = get_robot(inputs.scene.robot.name)
    result = decompose_scene(
        read_ply(inputs.splat_ply),
        robot,
        inputs.manifest.robot.capture_joint_positions,
        inputs.scene,
    )
    checked = tuple(check_decomposition_gates(gates, result.stats.background_near_robot_fraction))
    if any(not g.passed for g in checked):
        why = f"decomposition quality gate failed: {failure_message(list(checked))}"
        return DecomposeResult(False, why, result, checked)
    save_decomposition(result, inputs.out_dir)
    progress(0.8, "rendering the fixed camera at the capture viewpoint")
    view_psnr = None
    if inputs.fixed_still is not None:
        still = np.asarray(Image.open(inputs.fixed_still).convert("RGB"))
        view_psnr, front = render_capture_view(result.scene_splats(), robot, inputs.manifest, still)
        Image.fromarray(front).save(inputs.out_dir / "capture_view.png")
    return DecomposeResult(True, "decomposed", result, checked, view_psnr)


__all__ = [
    "AlignInputs",
    "AlignResult",
    "DecomposeInputs",
    "DecomposeResult",
    "ReconstructInputs",
    "ReconstructParams",
    "ReconstructResult",
    "misregistration_gate",
    "run_align",
    "run_decompose",
    "run_reconstruct",
]
