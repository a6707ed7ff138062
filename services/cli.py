"""The `dream` command: serve the API, run workers and beat, administer tenants and keys,
submit and watch jobs, and run a whole job embedded (no servers)."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from services.settings import get_settings

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help=__doc__, pretty_exceptions_enable=False
)
admin = typer.Typer(no_args_is_help=True, help="Tenants and API keys.")
db = typer.Typer(no_args_is_help=True, help="Database migrations.")
scene = typer.Typer(no_args_is_help=True, help="Scene descriptions (the compact sim world).")
capture = typer.Typer(no_args_is_help=True, help="Synthetic workspace captures.")
dataset = typer.Typer(no_args_is_help=True, help="Published LeRobot datasets.")
app.add_typer(admin, name="admin")
app.add_typer(db, name="db")
app.add_typer(scene, name="scene")
app.add_typer(capture, name="capture")
app.add_typer(dataset, name="dataset")

TERMINAL = {"succeeded", "failed", "cancelled"}


def _setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


@app.command()
def serve(
    host: str = "127.0.0.1", port: int = 8000, workers: int = 1, log_level: str = "info"
) -> None:
    """Run the HTTP API (uvicorn)."""
    import uvicorn

    _setup_logging(log_level.upper())
    uvicorn.run(
        "services.api.main:app",
        host=host,
        port=port,
        workers=workers,
        log_level=log_level,
        access_log=False,
    )


@app.command()
def worker(
    queues: Annotated[str, typer.Option(help="comma-separated queues to consume")] = "ingest",
    concurrency: int = 1,
    pool: Annotated[str, typer.Option(help="prefork | solo | threads")] = "prefork",
    name: Annotated[str | None, typer.Option(help="worker node name")] = None,
    log_level: str = "info",
) -> None:
    """Run a Celery worker on the given queues."""
    from services.core.dag import Queue
    from services.workers.celery_app import get_celery

    wanted = [q.strip() for q in queues.split(",") if q.strip()]
    unknown = [q for q in wanted if q not in {x.value for x in Queue}]
    if unknown:
        raise typer.BadParameter(f"unknown queues {unknown}; known: {[q.value for q in Queue]}")
    argv = [
        "worker",
        "-Q",
        ",".join(wanted),
        "--concurrency",
        str(concurrency),
        "--pool",
        pool,
        "--loglevel",
        log_level,
        "--without-gossip",
        "--without-mingle",
    ]
    if name:
        argv += ["-n", name]
    get_celery().worker_main(argv)


@app.command()
def beat(log_level: str = "info") -> None:
    """Run Celery beat (periodic reconciliation; fine-tune schedules when they exist)."""
    from services.workers.celery_app import get_celery

    get_celery().start(["beat", "--loglevel", log_level])


@app.command()
def reconcile() -> None:
    """Re-send stalled shards once (what the workers' reconciler thread does periodically)."""
    from services.workers.tasks import reconcile_once

    typer.echo(f"re-sent {reconcile_once()} shards")


@db.command("upgrade")
def db_upgrade(revision: str = "head") -> None:
    """Apply migrations to DREAM_DATABASE_URL."""
    from services.store.migrate import upgrade_database

    upgrade_database(get_settings().database_url, revision)
    typer.echo("database is at " + revision, err=True)


@admin.command("create-tenant")
def create_tenant(name: str) -> None:
    """Create a tenant; prints its id."""
    from services.store import repo
    from services.store.db import session_scope

    with session_scope(get_settings().database_url) as s:
        if repo.get_tenant_by_name(s, name=name):
            raise typer.BadParameter(f"tenant {name!r} exists")
        typer.echo(repo.create_tenant(s, name=name).id)


@admin.command("create-key")
def create_key(tenant: str, label: str = "") -> None:
    """Create an API key for a tenant (by name); prints the key once, it is stored hashed."""
    from services.store import repo
    from services.store.db import session_scope

    with session_scope(get_settings().database_url) as s:
        record = repo.get_tenant_by_name(s, name=tenant)
        if record is None:
            raise typer.BadParameter(f"no tenant {tenant!r}")
        _, key = repo.create_api_key(s, tenant_id=record.id, label=label)
    typer.echo(key)


def _client(api: str | None, key: str | None):
    import httpx

    settings = get_settings()
    key = key or (settings.api_key.get_secret_value() if settings.api_key else None)
    if not key:
        raise typer.BadParameter("no API key: pass --key or set DREAM_API_KEY")
    return httpx.Client(
        base_url=api or settings.api_url,
        timeout=httpx.Timeout(30, read=600),
        headers={"Authorization": f"Bearer {key}"},
    )


def _print_job(job: dict) -> None:
    typer.echo(f"job {job['id']}  {job['status']}  {job['instruction']!r}")
    for s in job.get("stage_summary", []):
        counts = " ".join(f"{k}={v}" for k, v in sorted(s["counts"].items()))
        typer.echo(f"  {s['stage']:<12} {s['state']:<10} {counts}")
    spec = job.get("task_spec")
    if spec:
        typer.echo(f"  goals: {', '.join(spec.get('goals', []))}")
    costs = job.get("costs")
    if costs:
        typer.echo(
            f"  human {costs['human_seconds']:.0f} s, machine wall "
            f"{costs['machine_wall_seconds']:.1f} s / cpu {costs['machine_cpu_seconds']:.1f} s"
        )
    if job.get("error"):
        typer.echo(f"  error: {job['error']}")


def _fail_http(resp) -> None:
    try:
        body = resp.json()
    except ValueError:
        body = resp.text
    typer.echo(f"HTTP {resp.status_code}: {json.dumps(body, indent=2)}", err=True)
    raise typer.Exit(1)


def _watch(client, job_id: str, interval: float = 2.0) -> dict:
    last = None
    while True:
        resp = client.get(f"/v1/jobs/{job_id}")
        if resp.status_code != 200:
            _fail_http(resp)
        job = resp.json()
        line = [(s["stage"], s["state"]) for s in job["stage_summary"]]
        if line != last:
            _print_job(job)
            last = line
        if job["status"] in TERMINAL:
            return job
        time.sleep(interval)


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
    from services.core.errors import InvalidInput
    from services.core.manifest import parse_manifest
    from services.workers.executor import run_embedded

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
    if result.status == "succeeded" and result.dataset_dir is not None:
        from services.dataset.contact_sheet import write_contact_sheet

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


def _echo_invalid(exc) -> None:
    typer.echo(f"error: {exc.message}", err=True)
    for e in exc.errors:
        typer.echo(f"  {e['path']}: {e['message']}", err=True)


@scene.command("compose")
def scene_compose(
    manifest: Annotated[Path, typer.Argument(exists=True, dir_okay=False)],
    out: Annotated[Path, typer.Option(help="directory for scene.json + preview.png")] = Path(
        "scene"
    ),
) -> None:
    """Build a scene description from a manifest + the asset library, validate it (reach,
    interpenetration, support, camera view) and render a preview from the fixed camera."""
    from services.core.errors import InvalidInput
    from services.planner.scene_compose import compose_main

    try:
        scene_path, preview_path = compose_main(manifest, out)
    except InvalidInput as exc:
        _echo_invalid(exc)
        raise typer.Exit(2) from None
    typer.echo(f"scene: {scene_path}")
    typer.echo(f"preview: {preview_path}")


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
    from services.core.errors import InvalidInput
    from services.planner.sim.capture import capture_main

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


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()


@dataset.command("pull")
def dataset_pull(
    job_id: str,
    to: Annotated[Path, typer.Option("--to", help="directory to download into")],
    api: str | None = None,
    key: str | None = None,
) -> None:
    """Download a job's published dataset (every file checked against its sha256), ready for
    `lerobot-train --dataset.repo_id=REPO --dataset.root=TO`."""
    import hashlib
    import shutil
    from urllib.parse import unquote, urlparse

    with _client(api, key) as client:
        resp = client.get(f"/v1/jobs/{job_id}/dataset")
        if resp.status_code != 200:
            _fail_http(resp)
        info = resp.json()
        to.mkdir(parents=True, exist_ok=True)
        for f in info["files"]:
            dest = to / f["path"]
            dest.parent.mkdir(parents=True, exist_ok=True)
            url = f["url"]
            if url.startswith("file://"):  # embedded store: presigned URLs are local paths
                shutil.copyfile(unquote(urlparse(url).path), dest)
            else:
                import httpx  # a bare request: presigned URLs carry their own credentials

                with httpx.stream("GET", url, timeout=600) as r:
                    r.raise_for_status()
                    with dest.open("wb") as fh:
                        for chunk in r.iter_bytes(1 << 20):
                            fh.write(chunk)
            digest = hashlib.sha256(dest.read_bytes()).hexdigest()
            if digest != f["sha256"]:
                typer.echo(f"dataset pull: {f['path']}: sha256 mismatch", err=True)
                raise typer.Exit(1)
    typer.echo(
        f"dataset {info['repo_id']}: {info['episodes']} episodes, {info['frames']} frames -> {to}"
    )
    typer.echo(f"train: lerobot-train --dataset.repo_id={info['repo_id']} --dataset.root={to}")
