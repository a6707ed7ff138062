"""`dream finetune create/status/pull`: start a fine-tune run on published datasets, follow
it, and download a checkpoint (every file checked against its sha256) that lerobot's policy
class loads with `from_pretrained`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from services.cli.app import app
from services.cli.client import _client, _fail_http
from services.cli.dataset import download_verified

finetune = typer.Typer(no_args_is_help=True, help="Fine-tune runs (lerobot) on published datasets.")
app.add_typer(finetune, name="finetune")


def _option_value(text: str):
    """A --option value as JSON when it parses (numbers, true/false/null), else the string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _print_run(run: dict) -> None:
    last = run["metrics"][-1] if run["metrics"] else None
    progress = f"step {last['step']} loss {last['loss']:.4g} lr {last['lr']:.3g}" if last else "-"
    steps = ", ".join(str(c["step"]) for c in run["checkpoints"]) or "none"
    typer.echo(f"run {run['id']}: {run['status']} ({progress}); checkpoints: {steps}")
    typer.echo(f"  datasets of jobs: {', '.join(run['dataset_job_ids'])}")
    typer.echo(f"  machine {run['machine_s']:.1f} s (GPU {run['gpu_s']:.1f} s), attempts "
               f"{run['attempts']}")
    if run.get("error"):
        typer.echo(f"  error: {run['error']}")


@finetune.command("create")
def finetune_create(
    jobs: Annotated[str | None, typer.Option(help="comma-separated job ids")] = None,
    labels: Annotated[str | None, typer.Option(help="comma-separated job labels")] = None,
    since_last_run: Annotated[bool, typer.Option(help="datasets since the previous run")] = False,
    policy: str = "act",
    steps: int = 2000,
    batch_size: int = 8,
    seed: int = 0,
    device: str = "auto",
    save_freq: int = 500,
    option: Annotated[
        list[str] | None, typer.Option(help="a lerobot policy field NAME=VALUE (repeatable)")
    ] = None,
    api: str | None = None,
    key: str | None = None,
) -> None:
    """Start a fine-tune run; prints its id."""
    selector: dict = {}
    if jobs:
        selector["jobs"] = [j.strip() for j in jobs.split(",") if j.strip()]
    if labels:
        selector["labels"] = [x.strip() for x in labels.split(",") if x.strip()]
    if since_last_run:
        selector["since_last_run"] = True
    options = {}
    for item in option or []:
        name, sep, value = item.partition("=")
        if not sep:
            raise typer.BadParameter(f"--option {item!r}: expected NAME=VALUE")
        options[name.strip()] = _option_value(value.strip())
    body = {"selector": selector, "policy": policy, "steps": steps, "batch_size": batch_size,
            "seed": seed, "device": device, "save_freq": save_freq, "policy_options": options}
    with _client(api, key) as client:
        resp = client.post("/v1/finetunes", json=body)
        if resp.status_code != 202:
            _fail_http(resp)
        _print_run(resp.json())


@finetune.command("status")
def finetune_status(
    run_id: str,
    as_json: Annotated[bool, typer.Option("--json", help="print the run as JSON")] = False,
    api: str | None = None,
    key: str | None = None,
) -> None:
    """A run's status, latest step, checkpoints and machine time."""
    with _client(api, key) as client:
        resp = client.get(f"/v1/finetunes/{run_id}")
        if resp.status_code != 200:
            _fail_http(resp)
        run = resp.json()
    if as_json:
        typer.echo(json.dumps(run, indent=2))
    else:
        _print_run(run)


@finetune.command("pull")
def finetune_pull(
    run_id: str,
    to: Annotated[Path, typer.Option("--to", help="directory to download into")],
    step: Annotated[int | None, typer.Option(help="checkpoint step (default: the last)")] = None,
    training_state: Annotated[
        bool, typer.Option(help="also the optimizer/RNG state (what a resume needs)")
    ] = False,
    api: str | None = None,
    key: str | None = None,
) -> None:
    """Download a checkpoint: TO/pretrained_model/ loads with the policy class's
    from_pretrained (e.g. ACTPolicy.from_pretrained("TO/pretrained_model"))."""
    with _client(api, key) as client:
        resp = client.get(f"/v1/finetunes/{run_id}")
        if resp.status_code != 200:
            _fail_http(resp)
        run = resp.json()
    checkpoints = {c["step"]: c for c in run["checkpoints"]}
    if not checkpoints:
        typer.echo(f"finetune pull: run {run_id} has no checkpoint yet ({run['status']})", err=True)
        raise typer.Exit(1)
    chosen = checkpoints.get(step if step is not None else max(checkpoints))
    if chosen is None:
        typer.echo(f"finetune pull: no checkpoint at step {step}; "
                   f"there are {sorted(checkpoints)}", err=True)
        raise typer.Exit(1)
    files = [f for f in chosen["files"]
             if training_state or f["path"].startswith("pretrained_model/")]
    written = download_verified(files, to, "finetune pull")
    typer.echo(f"checkpoint {chosen['step']} of run {run_id}: {written} files -> {to}")
    policy = run["request"].get("policy", "act")
    typer.echo(f"load: {policy} policy class .from_pretrained({to / 'pretrained_model'})")
