"""`dream submit` (one job, or `--batch` many through /v1/uploads + /v1/batches), `dream status`
(against a running API) and `dream run` (a whole job embedded: SQLite, a local directory,
in-process workers)."""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import httpx
import typer
from tqdm import tqdm

from services.cli.app import _echo_invalid, _setup_logging, app
from services.cli.client import TERMINAL, _client, _fail_http, _print_job, _watch
from services.core.errors import InvalidInput
from services.core.manifest import parse_manifest
from services.dataset.contact_sheet import write_contact_sheet
from services.workers.executor import run_embedded
from services.workers.submission import sha256_of_file


@app.command()
def submit(
    video: Annotated[Path | None, typer.Argument(exists=True, dir_okay=False)] = None,
    manifest: Annotated[Path | None, typer.Option(exists=True, dir_okay=False)] = None,
    api: str | None = None,
    key: str | None = None,
    idempotency_key: str | None = None,
    watch: bool = False,
    fixed_still: Annotated[Path | None, typer.Option(exists=True, dir_okay=False)] = None,
    wrist_still: Annotated[Path | None, typer.Option(exists=True, dir_okay=False)] = None,
    batch: Annotated[
        Path | None,
        typer.Option(
            exists=True,
            help="a directory of captures (each subdirectory: capture.mp4 + manifest.json "
            "[+ fixed_camera.png, wrist_camera.png, object_mesh.<name>.<ext>, "
            "object_video.<name>.<ext>]) or a .jsonl whose lines name local files "
            '(video, manifest, stills, "objects": {"object_mesh.<name>": PATH, ...})',
        ),
    ] = None,
) -> None:
    """Upload a video + manifest (+ the deployment-camera stills: by default
    fixed_camera.png / wrist_camera.png next to the video) to the API; with --watch, follow
    the job to the end. With --batch, upload every file once (/v1/uploads) and submit one
    batch (/v1/batches); idempotency keys come from the lines' content, so running it again
    makes no new jobs; --watch shows one progress bar per job."""
    if batch is not None:
        if video is not None or manifest is not None:
            raise typer.BadParameter("--batch takes neither VIDEO nor --manifest")
        _submit_batch(batch, api, key, watch)
        return
    if video is None or manifest is None:
        raise typer.BadParameter("give VIDEO and --manifest (or --batch DIR_OR_JSONL)")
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
            job = watch_events(client, job["id"])
            raise typer.Exit(0 if job["status"] == "succeeded" else 1)


# A dropped event stream is reopened this many times before the watch gives up on it.
WATCH_RECONNECTS = 5


def sse_events(lines: Iterable[str]) -> Iterator[tuple[str, str]]:
    """(event, data) of a text/event-stream body given line by line; comments are skipped."""
    event, data = "message", []
    for line in lines:
        if not line:
            if data:
                yield event, "\n".join(data)
            event, data = "message", []
        elif line.startswith(":"):
            continue
        else:
            name, _, value = line.partition(":")
            value = value.removeprefix(" ")
            if name == "event":
                event = value
            elif name == "data":
                data.append(value)


def watch_events(client: httpx.Client, job_id: str) -> dict:
    """Follows a job over `GET /v1/jobs/{id}/events` (Server-Sent Events: the server pushes a
    summary when a stage's counts change; no polling), printing each; returns the final report.
    Against a server without the stream it polls instead (`_watch`)."""
    url = f"/v1/jobs/{job_id}/events"
    for _ in range(WATCH_RECONNECTS):
        try:
            with client.stream("GET", url, timeout=httpx.Timeout(30, read=60)) as resp:
                if resp.status_code in (404, 405) and not _job_missing(resp):
                    return _watch(client, job_id)  # an older server: no event stream
                if resp.status_code != 200:
                    resp.read()
                    _fail_http(resp)
                for event, data in sse_events(resp.iter_lines()):
                    if event == "job":
                        _print_job(json.loads(data))
                    elif event in ("done", "gone"):
                        break
        except httpx.TransportError:
            time.sleep(1.0)  # the stream dropped (server restart, proxy): open it again
            continue
        final = client.get(f"/v1/jobs/{job_id}")
        if final.status_code != 200:
            _fail_http(final)
        job = final.json()
        if job["status"] in TERMINAL:
            return job
    return _watch(client, job_id)


def _job_missing(resp: httpx.Response) -> bool:
    """A 404 of the route itself says 'Not Found'; the job's own 404 names the job."""
    resp.read()
    try:
        return "job " in str(resp.json().get("detail", ""))
    except ValueError:
        return False


@app.command()
def status(
    job_id: str,
    api: str | None = None,
    key: str | None = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
    watch: Annotated[
        bool, typer.Option("--watch", help="follow the job over its event stream to its end")
    ] = False,
) -> None:
    """Show a job's state, stages and costs; with --watch, follow it until it finishes (exit
    status 0 when it succeeded)."""
    with _client(api, key) as client:
        if watch:
            job = watch_events(client, job_id)
            if as_json:
                typer.echo(json.dumps(job, indent=2))
            raise typer.Exit(0 if job["status"] == "succeeded" else 1)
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
    return {name: path.read_bytes() for name, path in _still_paths_for(video, fixed, wrist).items()}


def _still_paths_for(video: Path, fixed: Path | None, wrist: Path | None) -> dict[str, Path]:
    """{"fixed_still": path, "wrist_still": path} of the stills that exist: given paths, else
    fixed_camera.png / wrist_camera.png next to the video."""
    out = {}
    for name, given, default in (
        ("fixed_still", fixed, "fixed_camera.png"),
        ("wrist_still", wrist, "wrist_camera.png"),
    ):
        path = given or (video.parent / default)
        if path.is_file():
            out[name] = path
    return out


# --- dream submit --batch ------------------------------------------------------------------

_LINE_STILLS = {"fixed_still": "fixed", "wrist_still": "wrist"}


@dataclass(frozen=True)
class LocalJob:
    """One job of a local batch: where it came from (for messages), its files and manifest."""

    label: str
    video: Path
    manifest: dict[str, Any]
    stills: dict[str, Path] = field(default_factory=dict)  # fixed_still / wrist_still
    idempotency_key: str | None = None
    # "object_mesh.<name>" / "object_video.<name>" -> a local mesh / orbit video
    objects: dict[str, Path] = field(default_factory=dict)


def local_batch_jobs(source: Path) -> list[LocalJob]:
    """The jobs of `dream submit --batch`: each subdirectory of a directory holding
    capture.mp4 + manifest.json (as `dream capture synth` writes them, stills picked up
    beside the video, object files named object_mesh.<name>.<ext> / object_video.<name>.<ext>
    too), or the lines of a .jsonl file, {"video": PATH, "manifest": PATH or {...}, "stills":
    {"fixed": PATH, "wrist": PATH}, "objects": {"object_mesh.<name>": PATH,
    "object_video.<name>": PATH}, "idempotency_key": "..."} with paths relative to the file.
    Raises typer.BadParameter naming the directory or line at fault."""
    if source.is_dir():
        jobs = [
            LocalJob(
                d.name,
                d / "capture.mp4",
                _read_manifest(d / "manifest.json", d.name),
                _still_paths_for(d / "capture.mp4", None, None),
                objects=_object_files_in(d),
            )
            for d in sorted(source.iterdir())
            if (d / "capture.mp4").is_file() and (d / "manifest.json").is_file()
        ]
        if not jobs:
            raise typer.BadParameter(f"{source}: no subdirectory with capture.mp4 + manifest.json")
        return jobs
    jobs = []
    for number, text in enumerate(source.read_text().splitlines(), start=1):
        if text.strip():
            jobs.append(_local_job_from_line(source.parent, f"{source.name}:{number}", text))
    if not jobs:
        raise typer.BadParameter(f"{source}: no lines")
    return jobs


def _object_files_in(directory: Path) -> dict[str, Path]:
    """A capture directory's object files: object_mesh.<name>.<ext> / object_video.<name>.<ext>
    -> {"object_mesh.<name>": path, ...}."""
    return {
        path.name.rsplit(".", 1)[0]: path
        for path in sorted(directory.iterdir())
        if path.is_file() and path.name.startswith(_OBJECT_KINDS) and path.name.count(".") >= 2
    }


_OBJECT_KINDS = ("object_mesh.", "object_video.")


def _read_manifest(path: Path, label: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise typer.BadParameter(f"{label}: cannot read manifest {path}: {exc}") from None
    if not isinstance(data, dict):
        raise typer.BadParameter(f"{label}: manifest {path} is not a JSON object")
    return data


def _local_job_from_line(base: Path, label: str, text: str) -> LocalJob:
    try:
        line = json.loads(text)
    except ValueError as exc:
        raise typer.BadParameter(f"{label}: malformed JSON: {exc}") from None
    if not isinstance(line, dict) or "video" not in line or "manifest" not in line:
        raise typer.BadParameter(f'{label}: expected {{"video": PATH, "manifest": ...}}')

    def local(path: str, what: str) -> Path:
        resolved = base / path
        if not resolved.is_file():
            raise typer.BadParameter(f"{label}: {what} {resolved} does not exist")
        return resolved

    manifest = line["manifest"]
    if not isinstance(manifest, dict):
        manifest = _read_manifest(local(str(manifest), "manifest"), label)
    stills = {
        name: local(path, name)
        for name, short in _LINE_STILLS.items()
        if (path := (line.get("stills") or {}).get(short))
    }
    named = line.get("objects") or {}
    if not isinstance(named, dict) or not all(
        isinstance(part, str) and part.startswith(_OBJECT_KINDS) and isinstance(path, str)
        for part, path in named.items()
    ):
        raise typer.BadParameter(
            f'{label}: "objects" must map "object_mesh.<name>" / "object_video.<name>" to a path'
        )
    objects = {part: local(path, part) for part, path in named.items()}
    return LocalJob(
        label,
        local(line["video"], "video"),
        manifest,
        stills,
        line.get("idempotency_key"),
        objects,
    )


def _upload_file(client: httpx.Client, path: Path) -> dict[str, Any]:
    with path.open("rb") as fh:
        resp = client.post(
            "/v1/uploads",
            params={"filename": path.name},
            content=fh,
            headers={"Content-Type": "application/octet-stream"},
        )
    if resp.status_code not in (200, 201):
        _fail_http(resp)
    upload = resp.json()
    state = "new" if resp.status_code == 201 else "already stored"
    typer.echo(f"upload {upload['upload_id']}  {path}  ({upload['size']} bytes, {state})")
    return upload


def batch_line(job: LocalJob, uploads: dict[Path, dict[str, Any]]) -> dict[str, Any]:
    """The JSON line of a job for /v1/batches; its idempotency key, unless the job names one, is
    the sha256 of the manifest and the files' bytes, so the same line always has the same key."""
    video = uploads[job.video]
    stills = {_LINE_STILLS[name]: uploads[path]["upload_id"] for name, path in job.stills.items()}
    objects = {part: uploads[path]["upload_id"] for part, path in job.objects.items()}
    key = job.idempotency_key
    if key is None:
        content = {
            "manifest": job.manifest,
            "video": video["sha256"],
            "stills": {name: uploads[path]["sha256"] for name, path in job.stills.items()},
        }
        if job.objects:  # (lines without objects keep the keys they always had)
            content["objects"] = {p: uploads[path]["sha256"] for p, path in job.objects.items()}
        canonical = json.dumps(content, sort_keys=True, separators=(",", ":"))
        key = "dream-cli-" + hashlib.sha256(canonical.encode()).hexdigest()
    line = {
        "upload": video["upload_id"],
        "manifest": job.manifest,
        "stills": stills,
        "idempotency_key": key,
    }
    if objects:
        line["objects"] = objects
    return line


def _submit_batch(source: Path, api: str | None, key: str | None, watch: bool) -> None:
    jobs = local_batch_jobs(source)
    with _client(api, key) as client:
        uploads: dict[Path, dict[str, Any]] = {}
        by_sha256: dict[str, dict[str, Any]] = {}  # the same bytes at two paths: sent once
        for job in jobs:
            for path in (job.video, *job.stills.values(), *job.objects.values()):
                if path not in uploads:
                    sha = sha256_of_file(path)
                    if sha not in by_sha256:
                        by_sha256[sha] = _upload_file(client, path)
                    uploads[path] = by_sha256[sha]
        body = "\n".join(json.dumps(batch_line(job, uploads)) for job in jobs) + "\n"
        resp = client.post(
            "/v1/batches", content=body, headers={"Content-Type": "application/x-ndjson"}
        )
        if resp.status_code != 201:
            _fail_http(resp)
        batch = resp.json()
        typer.echo(f"batch {batch['batch_id']}: {len(batch['results'])} lines")
        for result, job in zip(batch["results"], jobs, strict=True):
            _print_line(result, job.label)
        ok = all(r["status"] in (200, 202) for r in batch["results"])
        if watch:
            batch = _watch_batch(client, batch["batch_id"])
            typer.echo(" ".join(f"{k}={v}" for k, v in sorted(batch["counts"].items())))
            ok = ok and set(batch["counts"]) <= {"succeeded"}
    raise typer.Exit(0 if ok else 1)


def _print_line(result: dict[str, Any], label: str) -> None:
    job = result.get("job")
    if job:
        replayed = " (replayed)" if result["replayed"] else ""
        typer.echo(
            f"  line {result['line']:>4}  {result['status']}  job {job['id']}  {label}{replayed}"
        )
    else:
        typer.echo(f"  line {result['line']:>4}  {result['status']}  {label}")
        for e in result["errors"]:
            typer.echo(f"        {e['path']}: {e['message']}")


def _watch_batch(client: httpx.Client, batch_id: str, interval: float = 2.0) -> dict[str, Any]:
    """Polls the batch until all its jobs are terminal, one tqdm bar (stage shards done) per
    job; returns the last batch report."""
    bars: dict[str, tqdm] = {}
    try:
        while True:
            resp = client.get(f"/v1/batches/{batch_id}")
            if resp.status_code != 200:
                _fail_http(resp)
            batch = resp.json()
            for result in batch["results"]:
                job = result.get("job")
                if not job:
                    continue
                bar = bars.get(job["id"])
                if bar is None:
                    bar = bars[job["id"]] = tqdm(
                        total=job["shards"],
                        desc=f"job {job['id'][:8]}",
                        unit="shard",
                        position=len(bars),
                        leave=True,
                    )
                bar.n = job["shards_succeeded"]
                bar.set_postfix_str(job["status"], refresh=False)
                bar.refresh()
            if batch["done"]:
                return batch
            time.sleep(interval)
    finally:
        for bar in bars.values():
            bar.close()
