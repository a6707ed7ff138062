"""Unit tests of the embedded object store (services/store/objects.py, LocalObjectStore): a
directory under tmp_path, no services."""

from __future__ import annotations

import hashlib
import io
from pathlib import Path
from urllib.parse import urlparse
from urllib.request import url2pathname

import pytest

from services.core.errors import ObjectNotFound, StorageError, StoreUnavailable
from services.store.objects import LocalObjectStore, ObjectInfo


@pytest.fixture
def store(tmp_path: Path) -> LocalObjectStore:
    store = LocalObjectStore(tmp_path / "store")
    store.ensure_ready()
    return store


def part_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.startswith(".part-")]


def test_ping_fails_until_the_directory_exists(tmp_path: Path):
    store = LocalObjectStore(tmp_path / "later")
    with pytest.raises(StoreUnavailable):
        store.ping()
    store.ensure_ready()
    store.ping()


def test_put_and_get_bytes_round_trip(store: LocalObjectStore):
    data = bytes(range(256)) * 40
    info = store.put_bytes("jobs/j1/ingest/0/probe.json", data)
    assert info == ObjectInfo("jobs/j1/ingest/0/probe.json", len(data),
                              hashlib.sha256(data).hexdigest())
    assert store.get_bytes("jobs/j1/ingest/0/probe.json") == data
    assert store.exists("jobs/j1/ingest/0/probe.json")
    assert store.size("jobs/j1/ingest/0/probe.json") == len(data)


def test_put_file_and_get_file(store: LocalObjectStore, tmp_path: Path):
    source = tmp_path / "in.bin"
    source.write_bytes(b"\x00\x01" * 1000)
    info = store.put_file("uploads/t/j/video.mp4", source)
    assert info.size == 2000
    target = tmp_path / "deep" / "er" / "out.bin"
    store.get_file("uploads/t/j/video.mp4", target)
    assert target.read_bytes() == source.read_bytes()


def test_put_stream_hashes_what_it_reads(store: LocalObjectStore):
    data = b"x" * (3 * 1024 * 1024 + 7)  # more than one copy chunk
    info = store.put_stream("big/blob", io.BytesIO(data))
    assert (info.size, info.sha256) == (len(data), hashlib.sha256(data).hexdigest())


def test_overwrite_replaces_and_leaves_no_part_files(store: LocalObjectStore):
    store.put_bytes("a/b.txt", b"first")
    store.put_bytes("a/b.txt", b"second")
    assert store.get_bytes("a/b.txt") == b"second"
    assert part_files(store.root) == []
    assert store.list("a/") == ["a/b.txt"]


def test_list_is_sorted_and_scoped_to_the_prefix(store: LocalObjectStore):
    for key in ("jobs/j1/tamp/1/x", "jobs/j1/tamp/0/y", "jobs/j1/ingest/0/z",
                "jobs/j10/tamp/0/x", "other/k"):
        store.put_bytes(key, key.encode())
    assert store.list("jobs/j1/") == ["jobs/j1/ingest/0/z", "jobs/j1/tamp/0/y",
                                      "jobs/j1/tamp/1/x"]
    assert store.list("jobs/j1/tamp/") == ["jobs/j1/tamp/0/y", "jobs/j1/tamp/1/x"]
    assert store.list("jobs/j") == [*store.list("jobs/j1/"), "jobs/j10/tamp/0/x"]
    assert store.list("nothing/here/") == []


def test_list_matches_by_string_prefix_like_s3(store: LocalObjectStore):
    for key in ("jobs/j1/a", "jobs/j10/b"):
        store.put_bytes(key, b"v")
    assert store.list("jobs/j1") == ["jobs/j1/a", "jobs/j10/b"]


def test_list_hides_part_files(store: LocalObjectStore):
    store.put_bytes("d/real", b"1")
    (store.root / "d" / ".part-abc").write_bytes(b"half")
    assert store.list("d/") == ["d/real"]


def test_delete_prefix_removes_only_that_prefix(store: LocalObjectStore):
    for key in ("jobs/j1/a", "jobs/j1/b/c", "jobs/j2/a"):
        store.put_bytes(key, b"v")
    assert store.delete_prefix("jobs/j1/") == 2
    assert store.list("jobs/") == ["jobs/j2/a"]
    assert store.delete_prefix("jobs/j1/") == 0


def test_delete_is_idempotent(store: LocalObjectStore):
    store.put_bytes("k", b"v")
    store.delete("k")
    store.delete("k")
    assert not store.exists("k")


def test_presigned_url_is_a_file_uri_of_the_object(store: LocalObjectStore):
    store.put_bytes("jobs/j1/out.txt", b"payload")
    url = store.presigned_url("jobs/j1/out.txt", expires_s=60)
    parsed = urlparse(url)
    assert parsed.scheme == "file"
    assert Path(url2pathname(parsed.path)).read_bytes() == b"payload"


@pytest.mark.parametrize("call", [
    lambda s: s.get_bytes("missing/key"),
    lambda s: s.get_file("missing/key", Path("/nonexistent/never-written")),
    lambda s: s.size("missing/key"),
    lambda s: s.presigned_url("missing/key", 60),
], ids=["get_bytes", "get_file", "size", "presigned_url"])
def test_missing_key_is_object_not_found(store: LocalObjectStore, call):
    with pytest.raises(ObjectNotFound):
        call(store)


@pytest.mark.parametrize("key", ["../escape", "a/../../escape", "/etc/passwd", "", "a\\b",
                                 ".."])
def test_unsafe_keys_are_rejected(store: LocalObjectStore, key: str, tmp_path: Path):
    with pytest.raises(StorageError, match="invalid object key") as info:
        store.put_bytes(key, b"x")
    assert not isinstance(info.value, ObjectNotFound)
    for call in (store.get_bytes, store.exists, store.delete):
        with pytest.raises(StorageError, match="invalid object key"):
            call(key)
    assert not (tmp_path / "escape").exists()


def test_dotted_names_that_are_not_parent_refs_are_fine(store: LocalObjectStore):
    store.put_bytes("a/..b/c..d", b"ok")
    assert store.list("a/") == ["a/..b/c..d"]


class _BrokenStream:
    """Yields some bytes, then fails like a dropped client connection."""

    def __init__(self) -> None:
        self._sent = False

    def read(self, n: int = -1) -> bytes:
        if not self._sent:
            self._sent = True
            return b"partial" * 100
        raise OSError("connection reset")


def test_failed_write_leaves_no_object(store: LocalObjectStore):
    with pytest.raises(StoreUnavailable, match="cannot write k/v"):
        store.put_stream("k/v", _BrokenStream())
    assert not store.exists("k/v")
    assert store.list("k/") == []


def test_failed_write_leaves_no_part_file(store: LocalObjectStore):
    with pytest.raises(StoreUnavailable):
        store.put_stream("k/v", _BrokenStream())
    assert part_files(store.root) == []


@pytest.mark.parametrize("prefix", ["../", "ABSOLUTE/out"])
def test_list_rejects_a_prefix_outside_the_store(store: LocalObjectStore, tmp_path: Path,
                                                 prefix: str):
    (tmp_path / "outside.txt").write_text("not in the store")
    store.put_bytes("inside", b"v")
    with pytest.raises(StorageError, match="invalid"):
        store.list(prefix.replace("ABSOLUTE", str(tmp_path)))
