"""`dream reconstruct`: the reconstruction stages (ingest, reconstruct, align, decompose) of one
capture on local files, through the same run_* calls and gates as the workers."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from services.cli.app import app
from services.core.errors import DreamError
from services.core.manifest import WorkspaceManifest, parse_manifest
from services.reconstruction.evaluation import ground_truth_report
from services.reconstruction.frames import IngestResult, run_ingest

# services.reconstruction.run (torch, open3d, pycolmap) and services.scene.compose (pybullet)
# are imported inside the command: they are worker extras, and the CLI also runs on the light
# API install.


@app.command()
def reconstruct(
    video: Annotated[Path, typer.Option(exists=True, dir_okay=False)],
    manifest: Annotated[Path, typer.Option(exists=True, dir_okay=False)],
    out: Annotated[Path, typer.Option(help="output directory")] = Path("build/reconstruct"),
    ground_truth: Annotated[
        Path | None, typer.Option(exists=True, dir_okay=False, help="ground_truth.json")
    ] = None,
    splat_preset: Annotated[str, typer.Option(help="demo | default | quality")] = "demo",
    fixed_still: Annotated[Path | None, typer.Option(exists=True, dir_okay=False)] = None,
    wrist_still: Annotated[Path | None, typer.Option(exists=True, dir_okay=False)] = None,
) -> None:
    """Reconstruct, align and decompose one capture outside a job (same code and gates as the
    stages); writes OUT/{frames, sfm, splat, align, assets, report.json}. Stills default to
    fixed_camera.png / wrist_camera.png beside the video. With --ground-truth (from `dream
    capture synth`) report the alignment error against it.
    Exit 0: every gate passed, 1: one failed (see OUT/report.json), 2: bad input."""
    stills = {
        kind: path
        for kind, given, name in (
            ("fixed", fixed_still, "fixed_camera.png"),
            ("wrist", wrist_still, "wrist_camera.png"),
        )
        if (path := given or video.parent / name).is_file()
    }
    report: dict[str, Any] = {"video": str(video)}
    try:
        workspace = parse_manifest(manifest.read_text())
        t = time.perf_counter()
        frames = run_ingest(video, out, workspace.generation.ingest)
        report["timings_s"] = {"ingest": time.perf_counter() - t}
    except (DreamError, OSError) as exc:
        print(f"reconstruct: {exc}", file=sys.stderr)
        raise typer.Exit(2) from exc
    truth = json.loads(ground_truth.read_text()) if ground_truth is not None else None
    why = _run_stages(out, workspace, stills, splat_preset, frames, truth, report)
    raise typer.Exit(_finish(out, report, why))


def _run_stages(
    out: Path,
    workspace: WorkspaceManifest,
    stills: dict[str, Path],
    splat_preset: str,
    frames: IngestResult,
    truth: dict | None,
    report: dict[str, Any],
) -> str:
    """reconstruct -> align -> decompose into out, each recorded in report; the first failed
    gate's reason ("" when all passed)."""
    # heavy: see the note at the top
    from services.reconstruction import run as stages
    from services.reconstruction.frames import frame_times
    from services.reconstruction.splat import SplatTrainParams
    from services.scene.compose import compose_scene

    timings = report["timings_s"]
    source_index = {f.file: f.source_frame_index for f in frames.report.frames}
    t = time.perf_counter()
    rec = stages.run_reconstruct(
        stages.ReconstructInputs(
            out / "frames", workspace, out, stills, frame_times=frame_times(frames.report.frames)
        ),
        stages.ReconstructParams(SplatTrainParams.preset(splat_preset)),
    )
    timings["reconstruct"] = time.perf_counter() - t
    report["reconstruct"] = rec.metrics
    if not rec.success:
        if truth is not None and rec.alignment_check is not None:
            report["alignment"] = rec.alignment_check.to_dict()
            report["error_vs_ground_truth"] = _errors(
                rec.sfm, rec.alignment_check, truth, source_index
            )
        return rec.reason
    t = time.perf_counter()
    aligned = stages.run_align(
        stages.AlignInputs(rec.sfm, out / "splat" / "splat.ply", workspace, out / "align", stills)
    )
    timings["align"] = time.perf_counter() - t
    report["alignment"] = aligned.metrics
    if truth is not None:
        report["error_vs_ground_truth"] = _errors(rec.sfm, aligned.alignment, truth, source_index)
    if not aligned.success:
        return aligned.reason
    t = time.perf_counter()
    decomposed = stages.run_decompose(
        stages.DecomposeInputs(
            aligned.splat_ply, compose_scene(workspace), workspace, out / "assets",
            fixed_still=stills.get("fixed"),
        )
    )  # fmt: skip
    timings["decompose"] = time.perf_counter() - t
    report["decomposition"] = decomposed.metrics
    return "" if decomposed.success else decomposed.reason


def _errors(sfm, alignment, truth: dict, source_index: dict[str, int]) -> dict[str, Any]:
    return ground_truth_report(sfm, alignment, truth, source_index)


def _finish(out: Path, report: dict[str, Any], why: str) -> int:
    """Write out/report.json, print it, and the exit code (1 when a gate failed)."""
    if why:
        report["failure"] = why
        print(f"reconstruct: {why}", file=sys.stderr)
    (out / "report.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    print(json.dumps({k: v for k, v in report.items() if k != "video"}, indent=2, default=str))
    return 1 if why else 0
