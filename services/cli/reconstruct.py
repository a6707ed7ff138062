"""`dream reconstruct`: SfM, splat training and alignment of one capture on local files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from services.cli.app import app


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
    """Reconstruct, align and decompose one capture outside a job (same code as the stages);
    with --ground-truth (from `dream capture synth`) report the alignment error against it.
    Exit 0: every gate passed, 1: one failed (see OUT/report.json), 2: bad input."""
    from services.reconstruction.pipeline import reconstruct_main

    raise typer.Exit(
        reconstruct_main(
            video,
            manifest,
            out,
            ground_truth=ground_truth,
            splat_preset=splat_preset,
            fixed_still=fixed_still,
            wrist_still=wrist_still,
        )
    )
