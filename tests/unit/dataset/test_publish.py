"""Unit tests of the publish stage (services/dataset/publish.py): every file listed with its
size and sha256 in path order, and the completion manifest's content and stored bytes (what
the API's /dataset endpoint reads)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from services.dataset.assemble import COMPLETION_MANIFEST
from services.dataset.publish import PublishInputs, run_publish


def make_dataset(root: Path) -> Path:
    """A tiny stand-in for an assembled LeRobot dataset: meta/info.json plus a few files."""
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(
        json.dumps({"total_episodes": 3, "total_frames": 42, "fps": 20})
    )
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000" / "file-000.parquet").write_bytes(b"\x00parquet" * 7)
    (root / "README.md").write_text("# card\n")
    (root / "videos").mkdir()
    (root / "videos" / "b.mp4").write_bytes(b"mp4" * 11)
    return root


def test_publish_lists_every_file_and_builds_the_completion_manifest(tmp_path):
    root = make_dataset(tmp_path / "dataset")
    result = run_publish(PublishInputs(root, "dream/job1", "datasets/t1/job1/"))
    paths = sorted(p for p in root.rglob("*") if p.is_file())
    assert [f["path"] for f in result.files] == [p.relative_to(root).as_posix() for p in paths]
    for f, p in zip(result.files, paths, strict=True):
        assert list(f) == ["path", "size", "sha256"]
        assert f["size"] == p.stat().st_size
        assert f["sha256"] == hashlib.sha256(p.read_bytes()).hexdigest()
    assert list(result.manifest) == ["repo_id", "prefix", "episodes", "frames", "fps", "files"]
    assert result.manifest["repo_id"] == "dream/job1"
    assert result.manifest["prefix"] == "datasets/t1/job1/"
    assert (result.manifest["episodes"], result.manifest["frames"]) == (3, 42)
    assert result.manifest["fps"] == 20
    assert result.manifest["files"] == result.files
    assert result.manifest_name == COMPLETION_MANIFEST
    assert result.manifest_bytes == (json.dumps(result.manifest, indent=2) + "\n").encode()
