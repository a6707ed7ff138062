"""Object storage: one interface, two implementations -- S3 through the MinIO SDK (MinIO,
versitygw, AWS S3) and a local directory for embedded mode. Every failure is a StorageError."""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import BinaryIO, Protocol

from services.core.errors import ObjectNotFound, StorageError, StoreUnavailable

PART_SIZE = 16 * 1024 * 1024  # multipart chunk; bounds memory per upload
_COPY_CHUNK = 1024 * 1024


@dataclass(frozen=True)
class ObjectInfo:
    key: str
    size: int
    sha256: str


class _HashingReader:
    """Wraps a binary stream; counts and hashes what is read through it."""

    def __init__(self, raw: BinaryIO) -> None:
        self._raw = raw
        self.size = 0
        self._hash = hashlib.sha256()

    def read(self, n: int = -1) -> bytes:
        data = self._raw.read(n)
        self.size += len(data)
        self._hash.update(data)
        return data

    @property
    def sha256(self) -> str:
        return self._hash.hexdigest()


def _check_key(key: str) -> str:
    if not key or key.startswith("/") or ".." in key.split("/") or "\\" in key:
        raise StorageError(f"invalid object key {key!r}")
    return key


class ObjectStore(Protocol):
    def ping(self) -> None: ...
    def ensure_ready(self) -> None: ...
    def put_stream(self, key: str, stream: BinaryIO, length: int = -1) -> ObjectInfo: ...
    def put_file(self, key: str, path: Path) -> ObjectInfo: ...
    def put_bytes(self, key: str, data: bytes) -> ObjectInfo: ...
    def get_file(self, key: str, path: Path) -> None: ...
    def get_bytes(self, key: str) -> bytes: ...
    def exists(self, key: str) -> bool: ...
    def size(self, key: str) -> int: ...
    def list(self, prefix: str) -> list[str]: ...
    def delete(self, key: str) -> None: ...
    def delete_prefix(self, prefix: str) -> int: ...
    def copy(self, source: str, dest: str) -> None: ...
    def presigned_url(self, key: str, expires_s: int) -> str: ...


class _StoreHelpers:
    """Shared by both implementations: everything expressed through put_stream/get_file."""

    def put_file(self, key: str, path: Path) -> ObjectInfo:
        path = Path(path)
        with path.open("rb") as fh:
            return self.put_stream(key, fh, length=path.stat().st_size)  # type: ignore[attr-defined]

    def put_bytes(self, key: str, data: bytes) -> ObjectInfo:
        import io

        return self.put_stream(key, io.BytesIO(data), length=len(data))  # type: ignore[attr-defined]

    def get_bytes(self, key: str) -> bytes:
        with tempfile.TemporaryDirectory() as tmp:
            target = Path(tmp) / "obj"
            self.get_file(key, target)  # type: ignore[attr-defined]
            return target.read_bytes()

    def download_prefix(self, prefix: str, dest: Path) -> list[Path]:
        """Downloads every object under `prefix` into dest, keeping relative paths."""
        out = []
        for key in self.list(prefix):  # type: ignore[attr-defined]
            rel = key[len(prefix) :].lstrip("/")
            target = Path(dest) / rel
            self.get_file(key, target)  # type: ignore[attr-defined]
            out.append(target)
        return out


class LocalObjectStore(_StoreHelpers):
    """Objects as files under one root directory (embedded mode). Writes are atomic renames."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root).resolve()

    def _path(self, key: str) -> Path:
        return self.root / _check_key(key)

    def ping(self) -> None:
        if not self.root.is_dir():
            raise StoreUnavailable(f"store directory {self.root} does not exist")

    def ensure_ready(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreUnavailable(f"cannot create store directory {self.root}: {exc}") from exc

    def put_stream(self, key: str, stream: BinaryIO, length: int = -1) -> ObjectInfo:
        target = self._path(key)
        reader = _HashingReader(stream)
        tmp = None
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".part-")
            with os.fdopen(fd, "wb") as out:
                while chunk := reader.read(_COPY_CHUNK):
                    out.write(chunk)
            os.replace(tmp, target)
        except BaseException as exc:
            if tmp is not None:
                Path(tmp).unlink(missing_ok=True)
            if isinstance(exc, OSError):
                raise StoreUnavailable(f"cannot write {key}: {exc}") from exc
            raise
        return ObjectInfo(key, reader.size, reader.sha256)

    def get_file(self, key: str, path: Path) -> None:
        source = self._path(key)
        if not source.is_file():
            raise ObjectNotFound(f"no object {key}")
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, path)

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def size(self, key: str) -> int:
        try:
            return self._path(key).stat().st_size
        except FileNotFoundError:
            raise ObjectNotFound(f"no object {key}") from None

    def list(self, prefix: str) -> list[str]:
        """Keys starting with `prefix` (plain string prefix, as S3 lists)."""
        if prefix.startswith("/") or ".." in prefix.split("/") or "\\" in prefix:
            raise StorageError(f"invalid key prefix {prefix!r}")
        start = self.root / prefix.rpartition("/")[0]
        if not start.is_dir():
            return []
        keys = []
        for path in start.rglob("*"):
            if path.is_file() and not path.name.startswith(".part-"):
                key = path.relative_to(self.root).as_posix()
                if key.startswith(prefix):
                    keys.append(key)
        return sorted(keys)

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def copy(self, source: str, dest: str) -> None:
        """Copies one object to another key (atomically replacing what is there)."""
        path = self._path(source)
        if not path.is_file():
            raise ObjectNotFound(f"no object {source}")
        with path.open("rb") as fh:
            self.put_stream(dest, fh)

    def delete_prefix(self, prefix: str) -> int:
        keys = self.list(prefix)
        for key in keys:
            self.delete(key)
        return len(keys)

    def presigned_url(self, key: str, expires_s: int) -> str:
        path = self._path(key)
        if not path.is_file():
            raise ObjectNotFound(f"no object {key}")
        return path.as_uri()


@dataclass(frozen=True)
class PresignSettings:
    """Who signs presigned URLs and for which endpoint (host:port); None: the store's own."""

    endpoint: str | None = None
    access_key: str | None = None
    secret_key: str | None = None
    secure: bool | None = None


class S3ObjectStore(_StoreHelpers):
    """Objects in one bucket of an S3 server, through the MinIO Python SDK."""

    def __init__(
        self,
        endpoint: str,
        access_key: str,
        secret_key: str,
        bucket: str,
        *,
        secure: bool = False,
        region: str | None = None,
        timeout_s: float = 10.0,
        presign: PresignSettings | None = None,
    ) -> None:
        import urllib3
        from minio import Minio

        http = urllib3.PoolManager(
            timeout=urllib3.Timeout(connect=timeout_s, read=max(60.0, timeout_s)),
            retries=urllib3.Retry(
                total=2, backoff_factor=0.2, status_forcelist=[500, 502, 503, 504]
            ),
            maxsize=16,
        )
        self.bucket = bucket
        self._client = Minio(
            endpoint,
            access_key=access_key,
            secret_key=secret_key,
            secure=secure,
            region=region,
            http_client=http,
        )
        # Presigned URLs are local HMAC math: a client of their own (the least-privilege key,
        # the public endpoint, a fixed region so signing never asks the server) never connects.
        self._signer = self._client
        if presign is not None:
            self._signer = Minio(
                presign.endpoint or endpoint,
                access_key=presign.access_key or access_key,
                secret_key=presign.secret_key or secret_key,
                secure=secure if presign.secure is None else presign.secure,
                region=region or "us-east-1",
            )

    @contextmanager
    def _translate(self, what: str) -> Iterator[None]:
        from minio.error import S3Error

        try:
            yield
        except S3Error as exc:
            if exc.code in ("NoSuchKey", "NoSuchObject", "NotFound"):
                raise ObjectNotFound(f"{what}: no such object") from None
            raise StoreUnavailable(f"{what}: {exc.code}: {exc.message}") from None
        except StorageError:
            raise
        except Exception as exc:  # urllib3 / socket errors: the store is unreachable
            raise StoreUnavailable(f"{what}: {type(exc).__name__}: {exc}") from None

    def ping(self) -> None:
        with self._translate("ping object store"):
            if not self._client.bucket_exists(self.bucket):
                raise StoreUnavailable(f"bucket {self.bucket} does not exist")

    def ensure_ready(self) -> None:
        with self._translate(f"create bucket {self.bucket}"):
            if not self._client.bucket_exists(self.bucket):
                self._client.make_bucket(self.bucket)

    def put_stream(self, key: str, stream: BinaryIO, length: int = -1) -> ObjectInfo:
        reader = _HashingReader(stream)
        with self._translate(f"put {key}"):
            self._client.put_object(
                self.bucket, _check_key(key), reader, length=length, part_size=PART_SIZE
            )
        return ObjectInfo(key, reader.size, reader.sha256)

    def get_file(self, key: str, path: Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with self._translate(f"get {key}"):
            self._client.fget_object(self.bucket, _check_key(key), str(path))

    def exists(self, key: str) -> bool:
        try:
            self.size(key)
            return True
        except ObjectNotFound:
            return False

    def size(self, key: str) -> int:
        with self._translate(f"stat {key}"):
            return int(self._client.stat_object(self.bucket, _check_key(key)).size)

    def list(self, prefix: str) -> list[str]:
        with self._translate(f"list {prefix}"):
            return sorted(
                o.object_name
                for o in self._client.list_objects(self.bucket, prefix=prefix, recursive=True)
            )

    def delete(self, key: str) -> None:
        with self._translate(f"delete {key}"):
            self._client.remove_object(self.bucket, _check_key(key))

    def copy(self, source: str, dest: str) -> None:
        """Server-side copy of one object to another key of the bucket."""
        from minio.commonconfig import CopySource

        with self._translate(f"copy {source} to {dest}"):
            self._client.copy_object(
                self.bucket, _check_key(dest), CopySource(self.bucket, _check_key(source))
            )

    def delete_prefix(self, prefix: str) -> int:
        from minio.deleteobjects import DeleteObject

        keys = self.list(prefix)
        with self._translate(f"delete {prefix}*"):
            errors = list(self._client.remove_objects(self.bucket, (DeleteObject(k) for k in keys)))
        if errors:
            raise StoreUnavailable(f"delete {prefix}*: {len(errors)} objects not deleted")
        return len(keys)

    def presigned_url(self, key: str, expires_s: int) -> str:
        # No stat: callers presign keys the artifacts table recorded; presigning is local math.
        with self._translate(f"presign {key}"):
            return self._signer.presigned_get_object(
                self.bucket, _check_key(key), expires=timedelta(seconds=expires_s)
            )


def object_store_from_settings(settings) -> LocalObjectStore | S3ObjectStore:
    """The store the settings point at: S3 when DREAM_S3_ENDPOINT is set, else a directory."""
    if settings.s3_endpoint:
        presign = PresignSettings(
            endpoint=settings.s3_public_endpoint,
            access_key=settings.s3_presign_access_key or None,
            secret_key=settings.s3_presign_secret_key.get_secret_value() or None,
            secure=settings.s3_public_secure,
        )
        return S3ObjectStore(
            settings.s3_endpoint,
            settings.s3_access_key,
            settings.s3_secret_key.get_secret_value(),
            settings.s3_bucket,
            secure=settings.s3_secure,
            region=settings.s3_region,
            presign=presign if presign != PresignSettings() else None,
        )
    return LocalObjectStore(settings.store_dir)
