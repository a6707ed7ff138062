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
    from services.synthetic.photometric import Photometric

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
    photometric: Photometric | None = None,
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
        photometric=photometric,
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
    shadows: Annotated[bool, typer.Option(help="the light casts shadow maps")] = False,
    specular: Annotated[
        float | None, typer.Option(help="specular coefficient (default 0.04; 0.8: glossy)")
    ] = None,
    exposure_drift: Annotated[
        float, typer.Option(help="auto-exposure drift scale (0: fixed, 1: about +-12 %)")
    ] = 1.0,
    white_balance_drift: Annotated[
        float, typer.Option(help="per-channel white-balance drift (0.05: +-5 %)")
    ] = 0.0,
    sensor_noise: Annotated[float, typer.Option(help="read noise, 8-bit levels")] = 0.0,
    video_bitrate_kbps: Annotated[
        int | None, typer.Option(help="H.264 average bitrate (phone: 1500-4000 at 640x480)")
    ] = None,
    video_crf: Annotated[int, typer.Option(help="H.264 constant quality otherwise")] = 17,
    still_jpeg_quality: Annotated[
        int | None, typer.Option(help="JPEG round trip of the deployment stills")
    ] = None,
    rolling_shutter_ms: Annotated[float, typer.Option(help="top-to-bottom readout time")] = 0.0,
    table_material: Annotated[str, typer.Option(help="wood | tiles | plain")] = "wood",
    wall_material: Annotated[str, typer.Option(help="painted | brick | tiles")] = "painted",
    photometric_seed: Annotated[
        int | None, typer.Option(help="seed of white balance and noise (default: --seed)")
    ] = None,
) -> None:
    """Render a hand-held capture of the workspace (video, deployment-camera stills,
    manifest.json, ground_truth.json), deterministic per seed. The photometric options add
    shadows, highlights, drift, noise, phone bitrates, rolling shutter and repetitive
    materials (brick, tiles); by default none of them changes a byte."""
    from services.synthetic.photometric import Photometric

    try:
        photometric = Photometric(
            shadows=shadows,
            specular=specular,
            exposure_drift=exposure_drift,
            white_balance_drift=white_balance_drift,
            sensor_noise=sensor_noise,
            video_bitrate_kbps=video_bitrate_kbps,
            video_crf=video_crf,
            still_jpeg_quality=still_jpeg_quality,
            rolling_shutter_ms=rolling_shutter_ms,
            table_material=table_material,  # type: ignore[arg-type]
            wall_material=wall_material,  # type: ignore[arg-type]
            seed=photometric_seed,
        )
    except ValueError as exc:
        typer.echo(f"capture synth: {exc}", err=True)
        raise typer.Exit(2) from None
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
            photometric=photometric,
        )
    except InvalidInput as exc:
        _echo_invalid(exc)
        raise typer.Exit(2) from None
