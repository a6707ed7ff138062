"""Unit tests of the `publish` stage adapter (services/workers/stages/publish.py) on a local
object store: every assembled file copied under datasets/{tenant}/{job}/, the completion
manifest uploaded last, a stale publication replaced, a missing dataset failing the shard."""

from __future__ import annotations

import json

import pytest

from services.core.errors import StageError
from services.core.manifest import parse_manifest
from services.dataset.assemble import COMPLETION_MANIFEST
from services.store.objects import LocalObjectStore
from services.workers.registry import ShardContext, load_stages
from tests.factories.paths import EXAMPLES


def publish_context(tmp_path, store) -> ShardContext:
    return ShardContext(
        job_id="job1",
        tenant_id="t1",
        stage="publish",
        shard=0,
        shards=1,
        attempt=1,
        manifest=parse_manifest((EXAMPLES / "fruit_packing" / "manifest.json").read_text()),
        upload_key="uploads/job1/video",
        store=store,
        workdir=tmp_path / "work",
    )


def test_publish_copies_the_dataset_and_writes_the_manifest_last(tmp_path):
    store = LocalObjectStore(tmp_path / "store")
    source = "jobs/job1/assemble/0/dataset/"
    files = {
        "meta/info.json": json.dumps({"total_episodes": 2, "total_frames": 9, "fps": 20}).encode(),
        "README.md": b"# card\n",
        "data/chunk-000/file-000.parquet": b"rows",
    }
    for rel, data in files.items():
        store.put_bytes(source + rel, data)
    store.put_bytes("datasets/t1/job1/stale.bin", b"old")
    outcome = load_stages()["publish"].run(publish_context(tmp_path, store))
    dest = "datasets/t1/job1/"
    keys = [a.key for a in outcome.artifacts]
    assert keys[-1] == dest + COMPLETION_MANIFEST
    assert sorted(keys[:-1]) == sorted(dest + rel for rel in files)
    assert not store.exists(dest + "stale.bin")
    manifest = json.loads(store.get_bytes(dest + COMPLETION_MANIFEST))
    assert manifest["repo_id"] == "dream/job1" and manifest["prefix"] == dest
    assert (manifest["episodes"], manifest["frames"], manifest["fps"]) == (2, 9, 20)
    assert sorted(f["path"] for f in manifest["files"]) == sorted(files)
    assert outcome.metrics == {"prefix": dest, "episodes": 2, "frames": 9}


def test_publish_without_an_assembled_dataset_fails(tmp_path):
    store = LocalObjectStore(tmp_path / "store")
    with pytest.raises(StageError, match="assembled dataset is missing"):
        load_stages()["publish"].run(publish_context(tmp_path, store))
