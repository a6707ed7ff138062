"""Unit tests of `dream admin revoke-key` (services/cli/admin.py) on a migrated SQLite database:
by id, by prefix or by the key itself, refused when unknown or ambiguous, and refused by the
API from the very next request."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from services.api import job_status
from services.api.app import create_app
from services.cli.main import app as dream
from services.settings import get_settings
from services.store import repo
from services.workers.executor import open_embedded


@pytest.fixture
def rt(tmp_path: Path, monkeypatch):
    runtime = open_embedded(tmp_path / "rt")
    monkeypatch.setenv("DREAM_DATABASE_URL", runtime.settings.database_url)
    monkeypatch.setenv("DREAM_STORE_DIR", str(runtime.settings.store_dir))
    monkeypatch.delenv("DREAM_S3_ENDPOINT", raising=False)
    get_settings.cache_clear()
    yield runtime
    get_settings.cache_clear()


def make_key(rt, tenant: str = "acme", label: str = "") -> tuple[str, str, str]:
    """(key id, shown prefix, plaintext key) of a new key of `tenant`."""
    with rt.session() as s:
        record = repo.get_tenant_by_name(s, name=tenant) or repo.create_tenant(s, name=tenant)
        key, plaintext = repo.create_api_key(s, tenant_id=record.id, label=label)
        return key.id, key.prefix, plaintext


def revoke(arg: str):
    return CliRunner().invoke(dream, ["admin", "revoke-key", arg])


@pytest.mark.parametrize("by", ["id", "prefix", "key"])
def test_a_revoked_key_is_refused_by_the_api_at_once(rt, by):
    key_id, prefix, plaintext = make_key(rt)
    _, _, other = make_key(rt, label="kept")
    headers = {"Authorization": f"Bearer {plaintext}"}
    with TestClient(create_app(rt.settings)) as client:
        assert client.get("/v1/jobs", headers=headers).status_code == 200
        result = revoke({"id": key_id, "prefix": prefix, "key": plaintext}[by])
        assert result.exit_code == 0, result.output
        assert f"key {key_id}" in result.output and "revoked" in result.output
        # The same app, no restart: refused once the status routes' key cache (KEY_TTL_S,
        # 0.5 s: services/api/job_status.py) has let the key's last answer go.
        time.sleep(job_status.KEY_TTL_S)
        assert client.get("/v1/jobs", headers=headers).status_code == 401
        kept = {"Authorization": f"Bearer {other}"}
        assert client.get("/v1/jobs", headers=kept).status_code == 200
    again = revoke(key_id)
    assert again.exit_code == 0 and "already revoked" in again.output


def test_an_unknown_key_is_refused_and_nothing_is_revoked(rt):
    key_id, _, _ = make_key(rt)
    result = revoke("dream_nosuch")
    assert result.exit_code != 0
    assert "no API key" in result.output
    with rt.session() as s:
        assert repo.active_api_key_by_id(s, key_id=key_id, tenant_id=_tenant_of(s, key_id))


def test_an_ambiguous_prefix_names_the_keys_and_revokes_none(rt):
    first, prefix, _ = make_key(rt)
    second, _, _ = make_key(rt)
    with rt.session() as s:  # two keys sharing a shown prefix (1 in 64^6, made here by hand)
        repo.api_keys_matching(s, id_or_prefix=second)[0].prefix = prefix
    result = revoke(prefix)
    assert result.exit_code != 0
    assert "matches 2 keys" in result.output and first in result.output
    with rt.session() as s:
        assert all(k.revoked_at is None for k in repo.api_keys_matching(s, id_or_prefix=prefix))


def _tenant_of(session, key_id: str) -> str:
    return repo.api_keys_matching(session, id_or_prefix=key_id)[0].tenant_id
