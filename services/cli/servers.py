"""`dream serve`, `dream worker`, `dream beat`, `dream reconcile`: the long-running processes."""

from __future__ import annotations

from typing import Annotated

import typer

from services.cli.app import _setup_logging, app
from services.core.dag import Queue
from services.workers.celery_app import get_celery


@app.command()
def serve(
    host: str = "127.0.0.1", port: int = 8000, workers: int = 1, log_level: str = "info"
) -> None:
    """Run the HTTP API (uvicorn)."""
    import uvicorn  # the api extra; workers and clients run without it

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
    """Run Celery beat: periodic reconciliation and the fine-tune schedules (fired once per slot
    from Postgres, so two beats never fire a slot twice; see README "Fine-tuning")."""
    get_celery().start(["beat", "--loglevel", log_level])


@app.command()
def reconcile() -> None:
    """Re-send stalled shards once (what the workers' reconciler thread does periodically)."""
    # Here only: importing the tasks module builds the Celery app from settings.
    from services.workers.tasks import reconcile_once

    typer.echo(f"re-sent {reconcile_once()} shards")
