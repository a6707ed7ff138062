"""Attempt-scoped outputs: a running attempt writes its shard's keys (jobs/{job}/{stage}/{shard}/)
under attempts/{job}/{stage}/{shard}/{attempt}/ instead, and only the attempt whose completion
wins promotes them to the shard's prefix, so no reader ever sees two attempts' outputs mixed."""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

from services.core.dag import stage_key
from services.store.objects import ObjectInfo, ObjectStore


def staging_prefix(job_id: str, stage: str, shard: int, attempt: int) -> str:
    """Where attempt `attempt` of a shard writes: attempts/{job}/{stage}/{shard}/{attempt}/."""
    return f"{attempts_prefix(job_id, stage, shard)}{attempt}/"


def attempts_prefix(job_id: str, stage: str, shard: int) -> str:
    """Every attempt's staging of a shard: attempts/{job}/{stage}/{shard}/ (deleted once one
    attempt's outputs are promoted: a killed attempt never deletes its own)."""
    return f"{attempts_root(job_id)}{stage}/{shard}/"


def attempts_root(job_id: str) -> str:
    """Every attempt's staging of every shard of a job: attempts/{job}/."""
    return f"attempts/{job_id}/"


def parse_staging_key(key: str) -> tuple[str, str, int, int] | None:
    """(job, stage, shard, attempt) of a key under staging_prefix, None for any other key."""
    parts = key.split("/")
    if len(parts) < 6 or parts[0] != "attempts" or not (parts[3] + parts[4]).isdigit():
        return None
    return parts[1], parts[2], int(parts[3]), int(parts[4])


def shard_prefix(job_id: str, stage: str, shard: int) -> str:
    """The shard's published prefix (what downstream stages read): jobs/{job}/{stage}/{shard}/."""
    return stage_key(job_id, stage, shard) + "/"


class AttemptStore:
    """An ObjectStore seen by one attempt: keys under the shard's own prefix are redirected to
    the attempt's staging prefix (writes, deletes and reads of its own outputs); every other key
    (inputs from upstream stages, the upload, published datasets) passes through unchanged.
    ObjectInfo returned by writes carries the key the object will have once promoted."""

    def __init__(self, inner: ObjectStore, own_prefix: str, staging: str) -> None:
        self.inner, self.own_prefix, self.staging = inner, own_prefix, staging

    def _map(self, key: str) -> str:
        if key.startswith(self.own_prefix):
            return self.staging + key[len(self.own_prefix) :]
        if key + "/" == self.own_prefix:  # the shard prefix itself, without its slash
            return self.staging
        return key

    def _unmap(self, key: str) -> str:
        if key.startswith(self.staging):
            return self.own_prefix + key[len(self.staging) :]
        return key

    def put_stream(self, key: str, stream: BinaryIO, length: int = -1) -> ObjectInfo:
        info = self.inner.put_stream(self._map(key), stream, length)
        return ObjectInfo(key, info.size, info.sha256)

    def put_file(self, key: str, path: Path) -> ObjectInfo:
        info = self.inner.put_file(self._map(key), path)
        return ObjectInfo(key, info.size, info.sha256)

    def put_bytes(self, key: str, data: bytes) -> ObjectInfo:
        info = self.inner.put_bytes(self._map(key), data)
        return ObjectInfo(key, info.size, info.sha256)

    def get_file(self, key: str, path: Path) -> None:
        self.inner.get_file(self._map(key), path)

    def get_bytes(self, key: str) -> bytes:
        return self.inner.get_bytes(self._map(key))

    def download_prefix(self, prefix: str, dest: Path) -> list[Path]:
        return self.inner.download_prefix(self._map(prefix), dest)

    def exists(self, key: str) -> bool:
        return self.inner.exists(self._map(key))

    def size(self, key: str) -> int:
        return self.inner.size(self._map(key))

    def list(self, prefix: str) -> list[str]:
        return [self._unmap(k) for k in self.inner.list(self._map(prefix))]

    def delete(self, key: str) -> None:
        self.inner.delete(self._map(key))

    def delete_prefix(self, prefix: str) -> int:
        return self.inner.delete_prefix(self._map(prefix))

    def copy(self, source: str, dest: str) -> None:
        self.inner.copy(self._map(source), self._map(dest))

    def presigned_url(self, key: str, expires_s: int) -> str:
        return self.inner.presigned_url(self._map(key), expires_s)

    def ping(self) -> None:
        self.inner.ping()

    def ensure_ready(self) -> None:
        self.inner.ensure_ready()


def promote(
    store: ObjectStore,
    staging: str,
    own_prefix: str,
    *,
    staged: list[str] | None = None,
    first_attempt: bool = False,
) -> int:
    """Makes the staged outputs the shard's outputs: the shard prefix is emptied, then every
    staged object is copied to it (server-side on S3). Idempotent: a promotion interrupted by a
    store outage is simply run again. Returns how many objects were promoted. `staged`: the
    keys under `staging`, when the caller listed them already. `first_attempt`: the shard's
    attempt 1 is promoting, so only an earlier try of this same promotion (the same keys) can
    have written the shard prefix, and emptying it is skipped (one listing less)."""
    staged = store.list(staging) if staged is None else staged
    if not first_attempt:
        store.delete_prefix(own_prefix)
    for key in staged:
        store.copy(key, own_prefix + key[len(staging) :])
    return len(staged)
