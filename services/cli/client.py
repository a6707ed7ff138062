"""Talking to a running API from the command line: the client from settings or flags, printing
a job, failing on an HTTP error, watching a job to its end."""

from __future__ import annotations

import json
import time

import httpx
import typer

from services.settings import get_settings

TERMINAL = {"succeeded", "failed", "cancelled"}


def _client(api: str | None, key: str | None) -> httpx.Client:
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
