"""The publish stage: what a published dataset consists of: its files (path, size, sha256, in
path order) and the completion manifest written after them under the dataset prefix."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.dataset.assemble import (
    COMPLETION_MANIFEST,
    DatasetSummary,
    completion_manifest,
    completion_manifest_bytes,
    file_listing,
)


@dataclass(frozen=True)
class PublishInputs:
    """The assembled dataset on local disk, its repo id and the prefix it is published under
    (datasets/{tenant}/{job}/)."""

    dataset_dir: Path
    repo_id: str
    prefix: str


@dataclass(frozen=True)
class PublishResult:
    """The files to copy (path relative to the dataset root, in order), then the completion
    manifest (named COMPLETION_MANIFEST, as stored) that must be written last."""

    files: list[dict[str, Any]]
    manifest: dict[str, Any]
    manifest_name: str
    manifest_bytes: bytes


def run_publish(inputs: PublishInputs) -> PublishResult:
    """List the dataset's files and build its completion manifest (counts from
    meta/info.json)."""
    root = Path(inputs.dataset_dir)
    info = json.loads((root / "meta" / "info.json").read_text())
    summary = DatasetSummary(
        root,
        inputs.repo_id,
        info.get("total_episodes"),
        info.get("total_frames"),
        info.get("fps"),
    )
    files = file_listing(root)
    manifest = completion_manifest(summary, inputs.prefix, files)
    return PublishResult(files, manifest, COMPLETION_MANIFEST, completion_manifest_bytes(manifest))


__all__ = ["PublishInputs", "PublishResult", "run_publish"]
