"""`dream scene compose` and `dream capture synth`: scene descriptions and synthetic captures."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from services.cli.app import _echo_invalid, capture, scene
from services.core.errors import InvalidInput

if TYPE_CHECKING:
    from services.synthetic.capture import CaptureResult

# The simulator and the capture generator (pybullet, trimesh) are imported inside the commands:
# they are a worker extra, and every `dream` command loads this module.


def capture_main(
    scene_path: str | Path,
    out: str | Path,
    *,
    seed: int = 0,
    robot: str | None = None,
    frames: int = 120,
    size: tuple[int, int] = (640, 480),
    textured_robot: bool = True,
    low_light: bool = False,
    motion_blur: bool = False,
    robot_in_video: bool = True,
) -> CaptureResult:
    """`dream capture synth`: synthesise a capture from a scene.json or manifest.json path
    into `out` and print a JSON summary on stdout; returns the CaptureResult."""
    from services.synthetic.capture import synthesize_capture

    result = synthesize_capture(
        scene_path,
        out,
        seed=seed,
        robot=robot,
        frames=frames,
        size=size,
        textured_robot=textured_robot,
        low_light=low_light,
        motion_blur=motion_blur,
        robot_in_video=robot_in_video,
    )
    json.dump(result.summary(), sys.stdout, indent=2)
    sys.stdout.write("\n")
    return result


@scene.command("compose")
def scene_compose(
    manifest: Annotated[Path, typer.Argument(exists=True, dir_okay=False)],
    out: Annotated[Path, typer.Option(help="directory for scene.json + preview.png")] = Path(
        "scene"
    ),
) -> None:
    """Build a scene description from a manifest + the asset library, validate it (reach,
    interpenetration, support, camera view) and render a preview from the fixed camera."""
    from services.planner.sim.preview import write_scene_preview

    try:
        scene_path, preview_path = write_scene_preview(manifest, out)
    except InvalidInput as exc:
        _echo_invalid(exc)
        raise typer.Exit(2) from None
    typer.echo(f"scene: {scene_path}")
    typer.echo(f"preview: {preview_path}")


@capture.command("synth")
def capture_synth(
    scene_path: Annotated[
        Path,
        typer.Option("--scene", exists=True, dir_okay=False, help="scene.json or manifest.json"),
    ],
    out: Annotated[Path, typer.Option(help="output directory")],
    seed: int = 0,
    robot: Annotated[str | None, typer.Option(help="xarm7 | panda | a registered robot")] = None,
    frames: int = 120,
    width: int = 640,
    height: int = 480,
    plain_robot: Annotated[bool, typer.Option(help="uniform robot surface (harder SfM)")] = False,
    low_light: bool = False,
    motion_blur: bool = False,
    robot_out_of_view: Annotated[
        bool, typer.Option(help="film the video without the robot (the stills still show it)")
    ] = False,
) -> None:
    """Render a hand-held capture of the workspace (video, deployment-camera stills,
    manifest.json, ground_truth.json), deterministic per seed."""
    try:
        capture_main(
            scene_path,
            out,
            seed=seed,
            robot=robot,
            frames=frames,
            size=(width, height),
            textured_robot=not plain_robot,
            low_light=low_light,
            motion_blur=motion_blur,
            robot_in_video=not robot_out_of_view,
        )
    except InvalidInput as exc:
        _echo_invalid(exc)
        raise typer.Exit(2) from None
