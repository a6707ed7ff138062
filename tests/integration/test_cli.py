"""The `dream` command against the real servers: admin, submit --watch, status."""

from __future__ import annotations

import json
import time

import httpx

from tests.factories.manifest import make_manifest
from tests.integration.helpers import run_dream as dream


def test_admin_submit_watch_and_status(api, workers, small_video, tmp_path):
    name = f"cli-{time.time_ns()}"
    created = dream("admin", "create-tenant", name)
    assert created.returncode == 0, created.stderr
    assert len(created.stdout.strip()) == 32
    assert dream("admin", "create-tenant", name).returncode != 0  # names are unique
    key = dream("admin", "create-key", name).stdout.strip()
    assert key.startswith("dream_") and len(key) > 40

    workers.start("ingest", "cli")
    manifest = tmp_path / "m.json"
    manifest.write_text(json.dumps(make_manifest(until="ingest", ingest={"frame_count": 8})))
    submitted = dream(
        "submit",
        str(small_video),
        "--manifest",
        str(manifest),
        "--api",
        api.url,
        "--key",
        key,
        "--watch",
    )
    assert submitted.returncode == 0, submitted.stdout + submitted.stderr
    assert "succeeded" in submitted.stdout
    job_id = submitted.stdout.split()[1]

    status = dream("status", job_id, "--api", api.url, "--key", key, "--json")
    assert status.returncode == 0, status.stderr
    assert json.loads(status.stdout)["status"] == "succeeded"
    assert dream("status", job_id, "--api", api.url, "--key", "dream_wrong").returncode == 1


def test_admin_revoke_key_is_refused_by_the_running_api_at_once(api):
    name = f"cli-revoke-{time.time_ns()}"
    assert dream("admin", "create-tenant", name).returncode == 0
    key = dream("admin", "create-key", name).stdout.strip()
    kept = dream("admin", "create-key", name).stdout.strip()
    headers = {"Authorization": f"Bearer {key}"}
    assert httpx.get(api.url + "/v1/jobs", headers=headers).status_code == 200

    revoked = dream("admin", "revoke-key", key[:12])  # the shown prefix
    assert revoked.returncode == 0, revoked.stderr
    assert "revoked" in revoked.stdout
    # The same server process, no restart: the next request is refused, the other key is not.
    assert httpx.get(api.url + "/v1/jobs", headers=headers).status_code == 401
    kept_headers = {"Authorization": f"Bearer {kept}"}
    assert httpx.get(api.url + "/v1/jobs", headers=kept_headers).status_code == 200
    unknown = dream("admin", "revoke-key", "dream_nosuch")
    assert unknown.returncode != 0 and "no API key" in unknown.stderr
