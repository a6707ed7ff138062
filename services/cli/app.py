"""The `dream` command's Typer application and its command groups; the modules beside this one
add their commands to them."""

from __future__ import annotations

import logging

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="The `dream` command: serve the API, run workers and beat, administer tenants and keys, "
    "submit and watch jobs, run a whole job or one stage embedded (no servers).",
    pretty_exceptions_enable=False,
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


def _setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _echo_invalid(exc) -> None:
    typer.echo(f"error: {exc.message}", err=True)
    for e in exc.errors:
        typer.echo(f"  {e['path']}: {e['message']}", err=True)
