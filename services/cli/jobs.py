"""`dream submit`, `dream status` (against a running API) and `dream run` (a whole job embedded:
SQLite, a local directory, in-process workers)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from services.cli.app import _echo_invalid, _setup_logging, app
from services.cli.client import _client, _fail_http, _print_job, _watch
from services.core.errors import InvalidInput
from services.core.manifest import parse_manifest
from services.dataset.contact_sheet import write_contact_sheet
from services.workers.executor import run_embedded


@app.command()
def submit(
    video: Annotated[Path, typer.Argument(exists=True, dir_okay=False)],
    manifest: Annotated[Path, typer.Option(exists=True, dir_okay=False)],
    api: str | None = None,
    key: str | None = None,
    idempotency_key: str | None = None,
    watch: bool = False,
    fixed_still: Annotated[Path | None, typer.Option(exists=True, dir_okay=False)] = None,
    wrist_still: Annotated[Path | None, typer.Option(exists=True, dir_okay=False)] = None,
) -> None:
    """Upload a video + manifest (+ the deployment-camera stills: by default
    fixed_camera.png / wrist_camera.png next to the video) to the API; with --watch, follow
    the job to the end."""
    headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
    stills = _stills_for(video, fixed_still, wrist_still)
    with _client(api, key) as client, video.open("rb") as fh:
        files = {
            "video": (video.name, fh, "application/octet-stream"),
            "manifest": ("manifest.json", manifest.read_bytes(), "application/json"),
        }
        for name, data in stills.items():
            files[name] = (f"{name}.png", data, "image/png")
        resp = client.post("/v1/jobs", headers=headers, files=files)
        if resp.status_code != 202:
            _fail_http(resp)
        job = resp.json()
        _print_job(job)
        if watch:
            job = _watch(client, job["id"])
            raise typer.Exit(0 if job["status"] == "succeeded" else 1)


@app.command()
def status(
    job_id: str,
    api: str | None = None,
    key: str | None = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Show a job's state, stages and costs."""
    with _client(api, key) as client:
        resp = client.get(f"/v1/jobs/{job_id}")
        if resp.status_code != 200:
            _fail_http(resp)
        if as_json:
            typer.echo(json.dumps(resp.json(), indent=2))
        else:
            _print_job(resp.json())


@app.command()
def run(
    video: Annotated[Path, typer.Argument(exists=True, dir_okay=False)],
    manifest: Annotated[Path, typer.Option(exists=True, dir_okay=False)],
    instruction: Annotated[str | None, typer.Option(help="overrides the manifest's")] = None,
    until: Annotated[str | None, typer.Option(help="stop after this stage")] = None,
    source_demos: Annotated[int | None, typer.Option(help="overrides generation")] = None,
    target_demos: Annotated[int | None, typer.Option(help="overrides generation")] = None,
    width: Annotated[int | None, typer.Option(help="rendered image width (generation)")] = None,
    height: Annotated[int | None, typer.Option(help="rendered image height")] = None,
    splat_preset: Annotated[str | None, typer.Option(help="demo | default | quality")] = None,
    workdir: Path = Path("dream-run"),
    quiet: bool = False,
    fixed_still: Annotated[Path | None, typer.Option(exists=True, dir_okay=False)] = None,
    wrist_still: Annotated[Path | None, typer.Option(exists=True, dir_okay=False)] = None,
) -> None:
    """Run the whole job in this process (SQLite + a local directory); prints the outputs.
    Deployment-camera stills default to fixed_camera.png / wrist_camera.png next to the
    video."""
    _setup_logging("WARNING")
    data = json.loads(manifest.read_text())
    if instruction:
        data["instruction"] = instruction
    overrides = {
        "until": until,
        "source_demos": source_demos,
        "target_demos": target_demos,
        "width": width,
        "height": height,
        "splat_preset": splat_preset,
    }
    data.setdefault("generation", {}).update({k: v for k, v in overrides.items() if v is not None})
    try:
        parsed = parse_manifest(data)
        result = run_embedded(
            video,
            parsed,
            workdir=workdir,
            show_progress=not quiet,
            stills=_stills_for(video, fixed_still, wrist_still),
        )
    except InvalidInput as exc:
        _echo_invalid(exc)
        raise typer.Exit(2) from None
    typer.echo("")
    _print_job(result.report)
    decompose = next(
        (st for st in result.report.get("stages", []) if st["stage"] == "decompose"), None
    )
    view_psnr = (decompose or {}).get("metrics", {}).get("capture_view_psnr_db")
    if view_psnr is not None:
        typer.echo(
            f"capture view: fixed camera rendered from the reconstruction vs the fixed still: "
            f"PSNR {view_psnr:.1f} dB ({result.store_dir}/jobs/{result.job_id}/decompose/0/"
            "capture_view.png)"
        )
    typer.echo(f"outputs: {result.store_dir}/jobs/{result.job_id}/")
    typer.echo(f"records: {result.workdir / 'dream.db'}")
    if result.log_dir is not None:
        typer.echo(f"shard logs: {result.log_dir}/ (what each shard printed while it ran)")
    if result.status == "succeeded" and result.dataset_dir is not None:
        episodes, frames, sheet = write_contact_sheet(
            result.dataset_dir,
            f"dream/{result.job_id}",
            result.workdir / "contact_sheet.png",
        )
        typer.echo(f"dataset: {result.dataset_dir} ({episodes} episodes, {frames} frames)")
        typer.echo(f"contact sheet: {sheet}")
        typer.echo(
            f"train: lerobot-train --dataset.repo_id=dream/{result.job_id} "
            f"--dataset.root={result.dataset_dir} --policy.type=act"
        )
    raise typer.Exit(0 if result.status == "succeeded" else 1)


def _stills_for(video: Path, fixed: Path | None, wrist: Path | None) -> dict[str, bytes]:
    """The deployment-camera stills to upload: given paths, else the files `dream capture
    synth` writes next to the video when they exist."""
    out = {}
    for name, given, default in (
        ("fixed_still", fixed, "fixed_camera.png"),
        ("wrist_still", wrist, "wrist_camera.png"),
    ):
        path = given or (video.parent / default)
        if path.is_file():
            out[name] = path.read_bytes()
    return out
