"""Presigned URLs signed by a least-privilege key and naming the public endpoint (issue 18 item
8), against the real MinIO: a read-only user made through MinIO's admin API signs them, the
URLs work for a download and name the configured host, and that key cannot write."""

from __future__ import annotations

import io
import time
from urllib.parse import parse_qs, urlsplit

import httpx
import pytest
from minio import Minio
from minio.credentials import StaticProvider
from minio.error import S3Error
from minio.minioadmin import MinioAdmin

from services.store.objects import PresignSettings, S3ObjectStore, object_store_from_settings


@pytest.fixture
def read_only_key(settings) -> tuple[str, str]:
    """A MinIO user that may only GET objects of the bucket."""
    admin = MinioAdmin(
        endpoint=settings.s3_endpoint,
        credentials=StaticProvider(
            settings.s3_access_key, settings.s3_secret_key.get_secret_value()
        ),
        secure=settings.s3_secure,
    )
    suffix = str(time.time_ns())
    access, secret = f"presign-{suffix}", f"presign-secret-{suffix}"
    admin.user_add(access, secret)
    policy = f"dream-read-{suffix}"
    admin.policy_add(
        policy,
        policy={
            "Version": "2012-10-17",
            "Statement": [
                {
                    "Effect": "Allow",
                    "Action": ["s3:GetObject"],
                    "Resource": [f"arn:aws:s3:::{settings.s3_bucket}/*"],
                }
            ],
        },
    )
    admin.policy_set(policy, user=access)
    yield access, secret
    admin.user_remove(access)
    admin.policy_remove(policy)


def _public_alias(endpoint: str) -> str:
    host, port = endpoint.rsplit(":", 1)
    return f"localhost:{port}" if host == "127.0.0.1" else endpoint


def test_urls_are_signed_by_the_read_only_key_for_the_public_endpoint(settings, read_only_key):
    access, secret = read_only_key
    public = _public_alias(settings.s3_endpoint)
    store = S3ObjectStore(
        settings.s3_endpoint,
        settings.s3_access_key,
        settings.s3_secret_key.get_secret_value(),
        settings.s3_bucket,
        secure=settings.s3_secure,
        presign=PresignSettings(endpoint=public, access_key=access, secret_key=secret),
    )
    key = f"jobs/presign-{time.time_ns()}/out.bin"
    store.put_bytes(key, b"least privilege")
    try:
        url = store.presigned_url(key, 60)
        parts = urlsplit(url)
        assert parts.netloc == public
        credential = parse_qs(parts.query)["X-Amz-Credential"][0]
        assert credential.startswith(f"{access}/") and settings.s3_access_key not in credential
        response = httpx.get(url, timeout=30)
        assert response.status_code == 200 and response.content == b"least privilege"

        # The signing key reads, nothing more.
        reader = Minio(settings.s3_endpoint, access_key=access, secret_key=secret,
                       secure=settings.s3_secure)
        with pytest.raises(S3Error) as refused:
            reader.put_object(settings.s3_bucket, key + ".overwrite", io.BytesIO(b"x"), 1)
        assert refused.value.code == "AccessDenied"
    finally:
        store.delete(key)


def test_the_settings_build_the_signer(settings, read_only_key):
    access, secret = read_only_key
    public = _public_alias(settings.s3_endpoint)
    configured = settings.model_copy(
        update={
            "s3_presign_access_key": access,
            "s3_presign_secret_key": type(settings.s3_secret_key)(secret),
            "s3_public_endpoint": public,
        }
    )
    store = object_store_from_settings(configured)
    key = f"jobs/presign-{time.time_ns()}/settings.bin"
    store.put_bytes(key, b"from settings")
    try:
        url = store.presigned_url(key, 60)
        assert urlsplit(url).netloc == public and f"X-Amz-Credential={access}%2F" in url
        assert httpx.get(url, timeout=30).content == b"from settings"
        # Without the presign settings the store signs with its own key, as before.
        plain = object_store_from_settings(settings).presigned_url(key, 60)
        assert f"X-Amz-Credential={settings.s3_access_key}%2F" in plain
    finally:
        store.delete(key)

