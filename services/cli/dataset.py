"""`dream dataset pull`: download a published dataset, every file checked against its sha256."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path
from typing import Annotated
from urllib.parse import unquote, urlparse

import httpx
import typer

from services.cli.app import dataset
from services.cli.client import _client, _fail_http


@dataset.command("pull")
def dataset_pull(
    job_id: str,
    to: Annotated[Path, typer.Option("--to", help="directory to download into")],
    api: str | None = None,
    key: str | None = None,
) -> None:
    """Download a job's published dataset (every file checked against its sha256), ready for
    `lerobot-train --dataset.repo_id=REPO --dataset.root=TO`."""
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
                # A bare request: presigned URLs carry their own credentials.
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
