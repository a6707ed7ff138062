"""`dream taskspec`, `dream plan`, `dream augment`: one planning stage run from the command line
on local files, through the same run_taskspec / run_tamp / run_augment the worker adapters
call (shards run in this process or in a process pool)."""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Annotated, Any

import typer

from services.cli.app import app
from services.core.errors import DreamError
from services.core.manifest import parse_manifest
from services.core.stdio import redirect_fd
from services.settings import get_settings

# The planner (torch, pybullet, OMPL) is imported inside the commands: it is a worker extra,
# and every `dream` command loads this module.


def taskspec_main(
    manifest_path: str | Path,
    instruction: str | None = None,
    translator: str | None = None,
    *,
    settings: Any = None,
) -> int:
    """`dream taskspec --manifest M.json [--instruction ...] [--translator offline|llm]`:
    print the task spec as JSON and return 0, or print why there is none to stderr and
    return 2. The instruction defaults to the manifest's, the translator to the stage's."""
    from services.planner.taskspec.spec import (
        TaskspecInputs,
        TaskspecParams,
        read_workspace,
        run_taskspec,
    )

    if translator is None:
        params = TaskspecParams(settings=settings)
    else:
        params = TaskspecParams(translator=translator, settings=settings)
    try:
        with redirect_fd(1, to=2):  # pybullet prints "argv[0]=" on import; keep JSON clean
            result = run_taskspec(
                TaskspecInputs(read_workspace(manifest_path), instruction), params
            )
    except DreamError as exc:
        print(f"taskspec: {exc}", file=sys.stderr)
        errors = getattr(exc, "errors", None) or []
        if len(errors) > 1:
            for error in errors:
                print(f"  {error.get('path', '')}: {error.get('message', '')}", file=sys.stderr)
        return 2
    print(result.spec_json(), end="")
    return 0


def _plan_shard(args: tuple) -> dict[str, Any]:
    """One `dream plan` shard (a process-pool task): the tamp stage into out/shard-K/."""
    manifest_path, out, total, shards, seed, shard, fps = args
    import torch

    from services.planner.tamp.shards import TampInputs, run_tamp
    from services.planner.taskspec.spec import build_task_spec, load_scene

    torch.set_num_threads(1)  # one process per core
    scene = load_scene(manifest_path)
    spec = build_task_spec(scene.instruction, scene, translator="offline")
    inputs = TampInputs(
        scene,
        spec,
        Path(out) / f"shard-{shard:04d}",
        shard=shard,
        shards=shards,
        total_demos=total,
        seed=seed,
        fps=fps,
    )
    return run_tamp(inputs).report


def plan_main(
    manifest_path: Path,
    demos: int,
    out: Path,
    *,
    seed: int | None = None,
    shards: int | None = None,
    workers: int = 1,
) -> int:
    """`dream plan`: demos for the manifest's task (offline translator) into out/demos/
    (all shards' files) and out/report.json (merged) with each shard's files under
    out/shard-K/. Returns 0 when every requested demo was produced, 1 when some were
    (the report says why the rest failed), 2 when none or the input is bad."""
    from services.planner.tamp.shards import DEMOS_DIR, merge_reports

    try:
        manifest = parse_manifest(Path(manifest_path).read_text())
    except (DreamError, OSError) as exc:
        print(f"plan: {exc}", file=sys.stderr)
        return 2
    seed = manifest.generation.seed if seed is None else seed
    fps = manifest.generation.fps
    shards = shards or max(1, math.ceil(demos / 10))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(manifest_path, out, demos, shards, seed, k, fps) for k in range(shards)]
    t0 = time.perf_counter()
    print(f"plan: {demos} demos in {shards} shard(s), {workers} worker(s)", file=sys.stderr)
    try:
        if workers > 1:
            with ProcessPoolExecutor(max_workers=min(workers, os.cpu_count() or 1)) as pool:
                reports = []
                for report in pool.map(_plan_shard, jobs):
                    reports.append(report)
                    print(
                        f"plan: shard {report['shard']}: {report['successes']}/"
                        f"{report['requested']} demos, {report['attempts']} episodes",
                        file=sys.stderr,
                    )
        else:
            reports = []
            for job in jobs:
                reports.append(_plan_shard(job))
                r = reports[-1]
                print(
                    f"plan: shard {r['shard']}: {r['successes']}/{r['requested']} demos, "
                    f"{r['attempts']} episodes",
                    file=sys.stderr,
                )
    except DreamError as exc:
        print(f"plan: {exc}", file=sys.stderr)
        return 2
    demo_dir = out / DEMOS_DIR
    demo_dir.mkdir(exist_ok=True)
    for stale in demo_dir.glob("*.npz"):
        stale.unlink()
    for k in range(shards):
        for path in sorted((out / f"shard-{k:04d}" / DEMOS_DIR).glob("*.npz")):
            shutil.copyfile(path, demo_dir / path.name)
    merged = merge_reports(reports) | {"wall_s": round(time.perf_counter() - t0, 3)}
    (out / "report.json").write_text(json.dumps(merged, indent=2) + "\n")
    print(json.dumps(merged, indent=2))
    produced = merged["successes"]
    if produced == 0:
        message = next((r.get("message") for r in reports if r.get("message")), "")
        print(f"plan: {message}", file=sys.stderr)
        return 2
    return 0 if produced >= demos else 1


def _augment_shard(args: tuple) -> dict[str, Any]:
    """One `dream augment` shard (a process-pool task): the augment stage into out/shard-A/."""
    manifest_path, source_dir, out, seed, shard, per_shard = args
    import torch

    from services.planner.augment.shards import AugmentInputs, run_augment
    from services.planner.tamp.shards import load_demos
    from services.planner.taskspec.spec import build_task_spec, load_scene

    torch.set_num_threads(1)
    scene = load_scene(manifest_path)
    spec = build_task_spec(scene.instruction, scene, translator="offline")
    inputs = AugmentInputs(
        scene,
        spec,
        load_demos(Path(source_dir)),
        Path(out) / f"shard-{shard:04d}",
        shard=shard,
        trials_per_shard=per_shard,
        seed=seed,
    )
    return run_augment(inputs).report | {"shard": shard}


def augment_main(
    source_dir: Path,
    manifest_path: Path,
    accepted: int,
    out: Path,
    *,
    seed: int | None = None,
    trials_per_shard: int = 50,
    workers: int = 1,
    max_trials: int | None = None,
) -> int:
    """`dream augment`: run shards of trials_per_shard trials (in waves of `workers`
    processes) until `accepted` trials are accepted or max_trials (default 4 x accepted)
    were run; copy the first `accepted` in trial order to out/accepted/ and write
    out/report.json. Exit 0 when enough were accepted, 1 when fewer, 2 on bad input."""
    from services.planner.augment.shards import TRIALS_DIR, first_accepted, merge_augment_reports
    from services.planner.tamp.shards import load_demos

    try:
        manifest = parse_manifest(Path(manifest_path).read_text())
        if not load_demos(Path(source_dir)):
            raise DreamError(f"no source demos (*.npz) under {source_dir}")
    except (DreamError, OSError, ValueError) as exc:
        print(f"augment: {exc}", file=sys.stderr)
        return 2
    seed = manifest.generation.seed if seed is None else seed
    max_trials = max_trials or max(4 * accepted, trials_per_shard)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reports: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    shard = 0
    pool = (
        ProcessPoolExecutor(max_workers=min(workers, os.cpu_count() or 1)) if workers > 1 else None
    )
    try:
        while (
            sum(r["accepted"] for r in reports) < accepted and shard * trials_per_shard < max_trials
        ):
            got = sum(r["accepted"] for r in reports)
            rate = max(got / max(sum(r["trials"] for r in reports), 1), 0.05) if reports else 0.8
            wave = max(1, min(workers, math.ceil((accepted - got) / rate / trials_per_shard)))
            wave = min(wave, math.ceil((max_trials - shard * trials_per_shard) / trials_per_shard))
            jobs = [
                (manifest_path, source_dir, out, seed, s, trials_per_shard)
                for s in range(shard, shard + wave)
            ]
            results = pool.map(_augment_shard, jobs) if pool else map(_augment_shard, jobs)
            for r in results:
                reports.append(r)
                print(
                    f"augment: shard {r['shard']}: {r['accepted']}/{r['trials']} accepted",
                    file=sys.stderr,
                )
            shard += wave
    finally:
        if pool is not None:
            pool.shutdown()
    files = [p for s in range(shard) for p in (out / f"shard-{s:04d}" / TRIALS_DIR).glob("*.npz")]
    keep = first_accepted(files, accepted)
    dest = out / "accepted"
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir()
    for path in keep:
        shutil.copyfile(path, dest / path.name)
    merged = merge_augment_reports(reports) | {
        "requested": accepted,
        "kept": len(keep),
        "wall_s": round(time.perf_counter() - t0, 3),
        "trials_per_shard": trials_per_shard,
    }
    (out / "report.json").write_text(json.dumps(merged, indent=2) + "\n")
    print(json.dumps(merged, indent=2))
    return 0 if len(keep) >= accepted else 1


@app.command()
def taskspec(
    manifest: Annotated[Path, typer.Option(exists=True, dir_okay=False)],
    instruction: Annotated[str | None, typer.Option(help="overrides the manifest's")] = None,
    translator: Annotated[str | None, typer.Option(help="offline | llm")] = None,
) -> None:
    """Translate the instruction into goal atoms, the initial symbolic state and a staged
    success rubric over the fixed vocabulary; prints JSON (exit 0) or the reason (exit 2)."""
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
