"""`dream capture synth-object` and `dream object reconstruct`: a synthetic orbit of one library
object, and the object stage's reconstruction (splat, meshes, report.json) on local files."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from services.cli.app import _echo_invalid, app, capture
from services.core.errors import InvalidInput, StageError

# pybullet (the capture) and torch, open3d, pycolmap (the reconstruction) are imported inside
# the commands: they are worker extras, and every `dream` command loads this module.

object_app = typer.Typer(no_args_is_help=True, help="Object captures: your own objects.")
app.add_typer(object_app, name="object")


@capture.command("synth-object")
def capture_synth_object(
    asset: Annotated[str, typer.Option(help="library asset to film (banana, peach, block, ...)")],
    out: Annotated[Path, typer.Option(help="directory for capture.mp4 + ground_truth.json")],
    seed: Annotated[int, typer.Option(help="seeds the pose, the orbit, the camera, textures")] = 0,
    duration_s: Annotated[float, typer.Option(help="video length (seconds, 30 fps)")] = 15.0,
    width: Annotated[int, typer.Option(help="video width (pixels)")] = 480,
    height: Annotated[int, typer.Option(help="video height (pixels)")] = 360,
) -> None:
    """Film one library object at its native size resting on a textured table along a seeded
    orbit around it: OUT/capture.mp4 and OUT/ground_truth.json (mesh path, pose, size)."""
    from services.synthetic.object_capture import synthesize_object_capture

    try:
        result = synthesize_object_capture(
            asset, out, seed=seed, duration_s=duration_s, size=(width, height)
        )
    except InvalidInput as exc:
        _echo_invalid(exc)
        raise typer.Exit(2) from None
    json.dump(result.summary(), sys.stdout, indent=2)
    sys.stdout.write("\n")


@object_app.command(
    "reconstruct", context_settings={"allow_extra_args": True, "ignore_unknown_options": True}
)
def object_reconstruct(
    ctx: typer.Context,
    video: Annotated[Path, typer.Option(exists=True, dir_okay=False)],
    size_m: Annotated[
        float, typer.Option(help="longest extent (meters), or x y z: --size-m X Y Z")
    ],
    out: Annotated[Path, typer.Option(help="output directory")] = Path("build/object"),
    ground_truth: Annotated[
        Path | None,
        typer.Option(exists=True, dir_okay=False, help="ground_truth.json of synth-object"),
    ] = None,
) -> None:
    """Reconstruct one object video into OUT/splat.ply, OUT/visual.obj, OUT/collision/ and
    OUT/report.json (gates; with --ground-truth also Chamfer, volume ratio and silhouette
    IoU). Exit 0: every gate passed, 1: a gate failed or no object separated, 2: bad input."""
    from services.reconstruction.objects import reconstruct_object

    try:
        size = (size_m, *(float(v) for v in ctx.args))
    except ValueError:
        typer.echo(f"object: --size-m takes 1 or 3 lengths, got extra {ctx.args}", err=True)
        raise typer.Exit(2) from None
    try:
        result = reconstruct_object(video, size, out)
    except StageError as exc:
        typer.echo(f"object: {exc}", err=True)
        raise typer.Exit(1) from None
    except (InvalidInput, ValueError) as exc:
        typer.echo(f"object: {exc}", err=True)
        raise typer.Exit(2) from None
    if ground_truth is not None and result.visual_mesh is not None:
        write_truth_metrics(result.out_dir, json.loads(ground_truth.read_text()))
    typer.echo(result.report_path.read_text())
    raise typer.Exit(0 if result.passed else 1)


def write_truth_metrics(out_dir: Path, truth: dict) -> dict:
    """Compare OUT's visual.obj and splat.ply with a synth-object ground truth and add the
    numbers to OUT/report.json under "ground_truth"; returns them."""
    import trimesh

    from services.reconstruction.objects.metrics import compare_to_truth
    from services.renderer import read_ply
    from services.synthetic.object_capture import true_object_mesh

    mesh = trimesh.load(out_dir / "visual.obj", force="mesh", process=False)
    true_v, true_f = true_object_mesh(truth, frame="object")
    metrics = compare_to_truth(
        mesh.vertices, mesh.faces, read_ply(out_dir / "splat.ply"), true_v, true_f
    )
    report_path = out_dir / "report.json"
    report = json.loads(report_path.read_text())
    ratio = _scale_ratio(out_dir / "work", truth, report.get("scale"))
    if ratio is not None:
        metrics["scale_ratio_to_truth"] = ratio
        metrics["volume_ratio_at_true_scale"] = metrics["volume_ratio"] / ratio**3
    report["ground_truth"] = {"asset": truth.get("asset"), "seed": truth.get("seed"), **metrics}
    report_path.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return metrics


def _scale_ratio(work: Path, truth: dict, scale: float | None) -> float | None:
    """scale_ratio_to_truth from the SfM model the reconstruction left in work/ (its frames
    mapped to the capture's by work/frames.json); None without a model or a scale."""
    from services.reconstruction.evaluation import camera_pairs
    from services.reconstruction.objects.metrics import scale_ratio_to_truth
    from services.reconstruction.sfm import load_sfm_result

    if scale is None or not (work / "sfm" / "sfm_report.json").exists():
        return None
    sfm = load_sfm_result(work / "sfm", work / "frames")
    if not sfm.success:
        return None
    sampled = json.loads((work / "frames.json").read_text())["frames"]
    source = {f["file"]: f["source_frame_index"] for f in sampled}
    try:
        pairs = camera_pairs(sfm, truth, source, pose_key="table_from_camera")
    except ValueError:  # fewer than 2 registered frames with a true pose
        return None
    centres_sfm, centres_true = pairs.in_sfm[:, :3, 3], pairs.in_robot[:, :3, 3]
    if len(centres_sfm) < 3:
        return None
    return scale_ratio_to_truth(centres_sfm, centres_true, float(scale))
