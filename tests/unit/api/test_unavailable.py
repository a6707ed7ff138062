"""Unit tests of the API's 503 translation (services/api/app.py): with the object store down,
the body says which dependency is unavailable and never its endpoint, bucket or keys; the
detail goes to the server's log."""

from __future__ import annotations

import logging
import socket
from pathlib import Path

from fastapi.testclient import TestClient
from pydantic import SecretStr

from services.api.app import create_app
from services.api.problems import unavailable_reason
from services.core.errors import StoreUnavailable, TransientError
from services.store import repo
from services.store.models import Job
from services.workers.executor import open_embedded
from services.workers.submission import BrokerUnavailable

BUCKET = "tenant-secret-bucket-7f3a"


def closed_port() -> int:
    """A local port nothing listens on: a real client gets connection refused."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_a_store_outage_is_a_generic_503_without_host_bucket_or_key(tmp_path: Path, caplog):
    rt = open_embedded(tmp_path / "rt")
    with rt.session() as s:
        tenant = repo.create_tenant(s, name="acme")
        _, key = repo.create_api_key(s, tenant_id=tenant.id)
        job = Job(tenant_id=tenant.id, status="succeeded", instruction="put the block in the bowl",
                  manifest={}, dag=[], upload_key="uploads/x", upload_size=1,
                  upload_sha256="0" * 64)
        s.add(job)
        s.flush()
        job_id, tenant_id = job.id, tenant.id
    endpoint = f"127.0.0.1:{closed_port()}"
    settings = rt.settings.model_copy(update={
        "s3_endpoint": endpoint, "s3_bucket": BUCKET, "s3_region": "us-east-1",
        "s3_access_key": "AKIA-unit-test", "s3_secret_key": SecretStr("unit-test-s3-secret"),
    })
    headers = {"Authorization": f"Bearer {key}"}
    with caplog.at_level(logging.WARNING), TestClient(create_app(settings)) as client:
        assert client.get(f"/v1/jobs/{job_id}", headers=headers).status_code == 200
        resp = client.get(f"/v1/jobs/{job_id}/dataset", headers=headers)
    assert resp.status_code == 503 and resp.headers["Retry-After"] == "5"
    assert resp.json() == {"detail": "service unavailable: object store unavailable"}
    for secret in (endpoint, "127.0.0.1", BUCKET, tenant_id, "datasets/", "AKIA"):
        assert secret not in resp.text
    assert any(BUCKET in r.getMessage() or endpoint in r.getMessage() for r in caplog.records)


def test_each_unavailable_dependency_is_named_in_words_only():
    assert unavailable_reason(StoreUnavailable("bucket b at s3.internal:9000")) == (
        "object store unavailable"
    )
    assert unavailable_reason(BrokerUnavailable("redis://:pw@redis.internal:6379/0")) == (
        "message broker unavailable"
    )
    assert unavailable_reason(TransientError("llm.internal:8080 timed out")) == (
        "a dependency is unavailable"
    )
