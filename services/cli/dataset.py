"""`dream dataset pull`: download a published dataset, every file checked against its sha256."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Annotated
from urllib.parse import unquote, urlparse

import httpx
import typer

from services.cli.app import dataset
from services.cli.client import _client, _fail_http
from services.settings import get_settings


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
    download_verified(info["files"], to, "dataset pull")
    typer.echo(
        f"dataset {info['repo_id']}: {info['episodes']} episodes, {info['frames']} frames -> {to}"
    )
    typer.echo(f"train: lerobot-train --dataset.repo_id={info['repo_id']} --dataset.root={to}")


def download_verified(files: list[dict], to: Path, command: str) -> int:
    """Downloads listed files ({path, url, sha256}) under `to`, every one checked against its
    sha256; the number written. Every entry is checked before anything is written (a listing is
    the server's word): a path outside `to` or a URL that is neither http(s) nor a file of the
    local store ends the command with `command: refused: ...`."""
    store_dir = _local_store_dir()
    try:
        plan = [(f, _destination(to, f["path"]), _source(f["url"], store_dir)) for f in files]
    except ValueError as exc:
        typer.echo(f"{command}: refused: {exc}", err=True)
        raise typer.Exit(1) from None
    to.mkdir(parents=True, exist_ok=True)
    for f, dest, source in plan:
        dest.parent.mkdir(parents=True, exist_ok=True)
        if source is not None:  # embedded store: presigned URLs are local paths
            shutil.copyfile(source, dest)
        else:
            # A bare request: presigned URLs carry their own credentials.
            with httpx.stream("GET", f["url"], timeout=600) as r:
                r.raise_for_status()
                with dest.open("wb") as fh:
                    for chunk in r.iter_bytes(1 << 20):
                        fh.write(chunk)
        if hashlib.sha256(dest.read_bytes()).hexdigest() != f["sha256"]:
            typer.echo(f"{command}: {f['path']}: sha256 mismatch", err=True)
            raise typer.Exit(1)
    return len(plan)


def _destination(to: Path, rel: str) -> Path:
    """Where a listed file lands: under `to`, or ValueError naming the path (absolute, `..`,
    or through a link that leaves `to`)."""
    refused = ValueError(f"file path {rel!r} would land outside --to")
    if not isinstance(rel, str) or not rel or "\\" in rel or "\0" in rel:
        raise refused
    posix = PurePosixPath(rel)
    if posix.is_absolute() or PureWindowsPath(rel).is_absolute() or ".." in posix.parts:
        raise refused
    dest = to / rel
    root, resolved = to.resolve(), dest.resolve()
    if resolved == root or not resolved.is_relative_to(root):
        raise refused
    return dest


def _local_store_dir() -> Path | None:
    """The embedded store's directory when this machine uses one (no S3 endpoint), else None."""
    settings = get_settings()
    return None if settings.s3_endpoint else settings.store_dir.resolve()


def _source(url: str, store_dir: Path | None) -> Path | None:
    """The local file behind a file:// URL of the embedded store, None for http(s), else
    ValueError naming the URL (other schemes, file URLs outside the store directory)."""
    parsed = urlparse(url)
    if parsed.scheme in ("http", "https") and parsed.netloc:
        return None
    if parsed.scheme == "file" and parsed.netloc in ("", "localhost") and store_dir is not None:
        path = Path(unquote(parsed.path)).resolve()
        if path.is_relative_to(store_dir):
            return path
        raise ValueError(f"URL {url!r} is not a file of the local store ({store_dir})")
    raise ValueError(f"URL {url!r}: only http, https or a file of the local store")
