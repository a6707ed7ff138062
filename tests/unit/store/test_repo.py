"""Unit tests of the repository functions (services/store/repo.py) on a migrated SQLite file in
tmp_path: API keys at rest, tenant scoping, job pagination, artifacts, costs."""

from __future__ import annotations

import hashlib
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy.exc import IntegrityError

from services.core.costs import CostItem, summarise_costs
from services.store import repo
from services.store.db import session_scope
from services.store.migrate import upgrade_database
from services.store.models import ApiKey, Job, utcnow
from services.store.objects import ObjectInfo


@pytest.fixture
def db_url(tmp_path: Path) -> str:
    url = f"sqlite:///{tmp_path}/t.db"
    upgrade_database(url)
    return url


def make_tenant(url: str, name: str = "acme") -> str:
    with session_scope(url) as s:
        return repo.create_tenant(s, name=name).id


def make_job(url: str, tenant_id: str, *, status: str = "queued", age_s: float = 0.0) -> str:
    with session_scope(url) as s:
        job = Job(tenant_id=tenant_id, status=status, instruction="stack", manifest={},
                  dag=[], upload_key="uploads/x", upload_size=1, upload_sha256="0" * 64,
                  created_at=utcnow() - timedelta(seconds=age_s))
        s.add(job)
        s.flush()
        return job.id


def database_bytes(url: str) -> bytes:
    path = Path(url.split("///", 1)[1])
    return b"".join(p.read_bytes() for p in sorted(path.parent.glob(path.name + "*")))


def test_api_key_is_stored_only_as_its_sha256(db_url: str):
    tenant_id = make_tenant(db_url)
    with session_scope(db_url) as s:
        record, plaintext = repo.create_api_key(s, tenant_id=tenant_id, label="ci")
        key_hash, prefix = record.key_hash, record.prefix
    assert plaintext.startswith(repo.API_KEY_PREFIX) and len(plaintext) > 40
    assert key_hash == hashlib.sha256(plaintext.encode()).hexdigest()
    assert prefix == plaintext[:12]
    stored = database_bytes(db_url)
    assert key_hash.encode() in stored  # we are looking where the rows are written
    assert plaintext.encode() not in stored
    assert plaintext[len(prefix):].encode() not in stored


def test_api_key_authenticates_its_tenant_until_revoked(db_url: str):
    tenant_id = make_tenant(db_url)
    make_tenant(db_url, "other")
    with session_scope(db_url) as s:
        record, plaintext = repo.create_api_key(s, tenant_id=tenant_id)
        _, second = repo.create_api_key(s, tenant_id=tenant_id)
    with session_scope(db_url) as s:
        assert repo.tenant_for_api_key(s, key=plaintext).id == tenant_id
        assert repo.tenant_for_api_key(s, key=plaintext + "x") is None
        assert repo.tenant_for_api_key(s, key="") is None
        s.get(ApiKey, record.id).revoked_at = utcnow()
    with session_scope(db_url) as s:
        assert repo.tenant_for_api_key(s, key=plaintext) is None
        assert repo.tenant_for_api_key(s, key=second).id == tenant_id


def test_tenant_names_are_unique(db_url: str):
    make_tenant(db_url, "acme")
    with pytest.raises(IntegrityError), session_scope(db_url) as s:
        repo.create_tenant(s, name="acme")
    with session_scope(db_url) as s:
        assert repo.get_tenant_by_name(s, name="acme") is not None
        assert repo.get_tenant_by_name(s, name="nobody") is None


def test_get_job_is_scoped_to_its_tenant(db_url: str):
    mine, theirs = make_tenant(db_url, "mine"), make_tenant(db_url, "theirs")
    job_id = make_job(db_url, mine)
    with session_scope(db_url) as s:
        assert repo.get_job(s, tenant_id=mine, job_id=job_id).id == job_id
        assert repo.get_job(s, tenant_id=theirs, job_id=job_id) is None
        assert repo.get_job(s, tenant_id=None, job_id=job_id).id == job_id


def test_list_jobs_pages_newest_first(db_url: str):
    tenant_id, other = make_tenant(db_url), make_tenant(db_url, "other")
    ids = [make_job(db_url, tenant_id, age_s=100 - i) for i in range(5)]  # ids[-1] newest
    make_job(db_url, other)
    newest_first = ids[::-1]
    pages = []
    with session_scope(db_url) as s:
        for offset in (0, 2, 4, 6):
            page = repo.list_jobs(s, tenant_id=tenant_id, status=None, limit=2, offset=offset)
            assert page.total == 5
            pages.append([j.id for j in page.items])
    assert pages == [newest_first[0:2], newest_first[2:4], newest_first[4:5], []]


def test_list_jobs_filters_by_status(db_url: str):
    tenant_id = make_tenant(db_url)
    failed = [make_job(db_url, tenant_id, status="failed", age_s=i) for i in (1, 2)]
    make_job(db_url, tenant_id, status="succeeded")
    with session_scope(db_url) as s:
        page = repo.list_jobs(s, tenant_id=tenant_id, status="failed", limit=10, offset=0)
    assert (page.total, [j.id for j in page.items]) == (2, failed)


def test_record_artifacts_upserts_by_key(db_url: str):
    job_id = make_job(db_url, make_tenant(db_url))
    with session_scope(db_url) as s:
        repo.record_artifacts(s, job_id=job_id, stage="tamp", shard=0, objects=[
            ObjectInfo("jobs/j/tamp/0/b", 1, "1" * 64), ObjectInfo("jobs/j/tamp/0/a", 2, "2" * 64)])
    with session_scope(db_url) as s:
        repo.record_artifacts(s, job_id=job_id, stage="tamp", shard=0, objects=[
            ObjectInfo("jobs/j/tamp/0/a", 3, "3" * 64)])
    with session_scope(db_url) as s:
        arts = repo.list_artifacts(s, job_id=job_id)
        assert [(a.key, a.size, a.sha256[0]) for a in arts] == [
            ("jobs/j/tamp/0/a", 3, "3"), ("jobs/j/tamp/0/b", 1, "1")]
        assert repo.list_artifacts(s, job_id=job_id, stage="render") == []


def test_costs_round_trip_and_summarise(db_url: str):
    job_id = make_job(db_url, make_tenant(db_url))
    with session_scope(db_url) as s:
        repo.add_costs(s, job_id=job_id, items=[CostItem("human", "capture", 12.5, "measured")])
        for attempt in (1, 2):
            repo.add_costs(s, job_id=job_id, stage="tamp", shard=0, attempt=attempt, items=[
                CostItem("machine", "wall", 1.5, "measured", "cpu"),
                CostItem("machine", "cpu", 1.0, "measured", "cpu")])
    with session_scope(db_url) as s:
        costs = repo.list_costs(s, job_id=job_id)
    assert [(c.kind, c.category, c.attempt) for c in costs] == [
        ("human", "capture", 0), ("machine", "wall", 1), ("machine", "cpu", 1),
        ("machine", "wall", 2), ("machine", "cpu", 2)]
    assert summarise_costs(costs)["machine_wall_seconds"] == 3.0


def test_the_same_cost_entry_cannot_be_recorded_twice(db_url: str):
    job_id = make_job(db_url, make_tenant(db_url))
    item = CostItem("machine", "wall", 1.0, "measured")
    with pytest.raises(IntegrityError), session_scope(db_url) as s:
        repo.add_costs(s, job_id=job_id, items=[item], stage="tamp", shard=0, attempt=1)
        repo.add_costs(s, job_id=job_id, items=[item], stage="tamp", shard=0, attempt=1)


def test_idempotency_keys_are_per_tenant(db_url: str):
    a, b = make_tenant(db_url, "a"), make_tenant(db_url, "b")
    job_id = make_job(db_url, a)
    with session_scope(db_url) as s:
        repo.save_idempotency_key(s, tenant_id=a, key="k1", request_sha256="f" * 64,
                                  job_id=job_id)
    with session_scope(db_url) as s:
        assert repo.get_idempotency_key(s, tenant_id=a, key="k1").job_id == job_id
        assert repo.get_idempotency_key(s, tenant_id=b, key="k1") is None


def test_timestamps_read_back_from_sqlite_are_utc_aware(db_url: str):
    tenant_id = make_tenant(db_url)
    with session_scope(db_url) as s:
        tenant = repo.get_tenant_by_name(s, name="acme")
        assert tenant.id == tenant_id
        assert tenant.created_at.tzinfo is not None
