"""`dream taskspec`, `dream plan`, `dream augment`: one planning stage run from the command line
on local files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from services.cli.app import app
from services.settings import get_settings


@app.command()
def taskspec(
    manifest: Annotated[Path, typer.Option(exists=True, dir_okay=False)],
    instruction: Annotated[str | None, typer.Option(help="overrides the manifest's")] = None,
    translator: Annotated[str | None, typer.Option(help="offline | llm")] = None,
) -> None:
    """Translate the instruction into goal atoms, the initial symbolic state and a staged
    success rubric over the fixed vocabulary; prints JSON (exit 0) or the reason (exit 2)."""
    from services.planner.taskspec.spec import taskspec_main

    settings = get_settings()
    raise typer.Exit(
        taskspec_main(
            manifest,
            instruction=instruction,
            translator=translator or settings.taskspec_translator,
            settings=settings,
        )
    )


@app.command()
def plan(
    manifest: Annotated[Path, typer.Option(exists=True, dir_okay=False)],
    demos: Annotated[int, typer.Option(min=1, help="source demonstrations wanted")] = 50,
    out: Annotated[Path, typer.Option(help="output directory")] = Path("build/plan"),
    seed: Annotated[int | None, typer.Option(help="overrides generation.seed")] = None,
    shards: Annotated[int | None, typer.Option(min=1, help="default: one per 10 demos")] = None,
    workers: Annotated[int, typer.Option(min=1, help="parallel processes")] = 1,
) -> None:
    """Plan source demonstrations for the manifest's task (TAMP: skeletons, particles, OMPL,
    pybullet); writes OUT/demos/*.npz and OUT/report.json. Exit 0: all demos, 1: some,
    2: none (the reasons are printed)."""
    from services.planner.tamp.shards import plan_main

    raise typer.Exit(plan_main(manifest, demos, out, seed=seed, shards=shards, workers=workers))


@app.command()
def augment(
    source: Annotated[Path, typer.Option(exists=True, file_okay=False, help="dream plan --out")],
    manifest: Annotated[Path, typer.Option(exists=True, dir_okay=False)],
    accepted: Annotated[int, typer.Option(min=1, help="accepted demos wanted")] = 100,
    out: Annotated[Path, typer.Option(help="output directory")] = Path("build/augment"),
    seed: Annotated[int | None, typer.Option(help="overrides generation.seed")] = None,
    trials_per_shard: Annotated[int, typer.Option(min=1)] = 50,
    workers: Annotated[int, typer.Option(min=1, help="parallel processes")] = 1,
    max_trials: Annotated[int | None, typer.Option(help="default: 4 x accepted")] = None,
) -> None:
    """MimicGen-style augmentation of source demos: writes the first ACCEPTED accepted
    trials (trial order) to OUT/accepted/*.npz and OUT/report.json. Exit 0: enough
    accepted, 1: fewer (budget spent), 2: bad input."""
    from services.planner.augment.shards import augment_main

    raise typer.Exit(
        augment_main(
            source,
            manifest,
            accepted,
            out,
            seed=seed,
            trials_per_shard=trials_per_shard,
            workers=workers,
            max_trials=max_trials,
        )
    )
