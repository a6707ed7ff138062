"""Fixtures of the dashboard tests: an embedded runtime (SQLite + local store, migrated), the
API app on it with a session secret, tenants with keys, and jobs with a small DAG."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from services.api.app import create_app
from services.core.dag import DagNode, Queue
from services.store import repo
from services.workers import orchestrator
from services.workers.executor import open_embedded
from tests.factories.manifest import make_manifest

SESSION_SECRET = "unit-test-session-secret-0123456789abcdef"
DAG = [
    DagNode("ingest", Queue.INGEST, (), 1),
    DagNode("taskspec", Queue.TASKSPEC, (), 1),
    DagNode("tamp", Queue.TAMP, ("ingest", "taskspec"), 3),
]


@pytest.fixture
def rt(tmp_path: Path):
    return open_embedded(tmp_path / "rt", env="test", session_secret=SESSION_SECRET)


@pytest.fixture
def client(rt):
    with TestClient(create_app(rt.settings)) as c:
        yield c


@dataclass
class TenantKey:
    tenant_id: str
    key_id: str
    key: str


@pytest.fixture
def make_tenant(rt):
    def factory(name: str) -> TenantKey:
        with rt.session() as s:
            tenant = repo.create_tenant(s, name=name)
            record, key = repo.create_api_key(s, tenant_id=tenant.id)
            return TenantKey(tenant.id, record.id, key)

    return factory


@pytest.fixture
def make_job(rt):
    counter = iter(range(1000))

    def factory(tenant_id: str, instruction: str = "put the red block in the bowl") -> str:
        job_id = f"job{next(counter):04d}{tenant_id[:8]}"
        with rt.session() as s:
            orchestrator.create_job(
                s,
                job_id=job_id,
                tenant_id=tenant_id,
                manifest={**make_manifest(), "instruction": instruction},
                dag=DAG,
                upload_key=f"uploads/{tenant_id}/{job_id}/video.mp4",
                upload_filename="video.mp4",
                upload_size=1,
                upload_sha256="0" * 64,
                video_probe={},
                human_costs=[],
            )
        return job_id

    return factory


def csrf_of(html: str) -> str:
    match = re.search(r'name="csrf_token" value="([^"]+)"', html)
    assert match, "no CSRF token in the page"
    return match.group(1)


def sign_in(client: TestClient, key: str):
    form = client.get("/ui")
    return client.post(
        "/ui/login",
        data={"api_key": key, "csrf_token": csrf_of(form.text)},
        follow_redirects=False,
    )
