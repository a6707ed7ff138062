"""/healthz, /readyz and 503s: an API pointed at a database, broker or store that is down says
which one, and refuses submissions with 503 (never 500) without creating anything."""

from __future__ import annotations

import json

import httpx
import pytest

from tests.factories.manifest import make_manifest
from tests.integration.conftest import free_port, start_api, stop_process


def test_ready_when_everything_is_up(api):
    assert httpx.get(f"{api.url}/healthz").json() == {"status": "ok"}
    ready = httpx.get(f"{api.url}/readyz")
    assert ready.status_code == 200, ready.text
    assert ready.json()["checks"] == {"database": "ok", "broker": "ok", "store": "ok"}
    metrics = httpx.get(f"{api.url}/metrics").text
    assert "dream_http_requests_total" in metrics
    schema = httpx.get(f"{api.url}/v1/schemas/manifest").json()
    assert "robot" in schema["properties"]
    scene = httpx.get(f"{api.url}/v1/schemas/scene").json()
    assert {"support", "objects", "cameras"} <= set(scene["properties"])
    assert "/v1/jobs" in httpx.get(f"{api.url}/openapi.json").json()["paths"]


def _dead(kind: str, settings) -> dict[str, str]:
    port = free_port()  # nothing listens there
    if kind == "database":
        url = settings.database_url.rsplit("@", 1)[0] + f"@127.0.0.1:{port}/dream"
        return {"DREAM_DATABASE_URL": url}
    if kind == "broker":
        return {"DREAM_BROKER_URL": f"redis://127.0.0.1:{port}/0"}
    return {"DREAM_S3_ENDPOINT": f"127.0.0.1:{port}"}


@pytest.mark.parametrize("down", ["database", "broker", "store"])
def test_a_dependency_down_gives_503_and_says_which(
    down, settings, make_tenant, small_video, tmp_path, runtime
):
    tenant = make_tenant()
    server = start_api(tmp_path, **_dead(down, settings))
    try:
        ready = httpx.get(f"{server.url}/readyz", timeout=30)
        assert ready.status_code == 503
        checks = ready.json()["checks"]
        assert checks[down].startswith("unavailable")
        assert all(v == "ok" for k, v in checks.items() if k != down)
        with small_video.open("rb") as fh:
            resp = httpx.post(
                f"{server.url}/v1/jobs",
                headers=tenant.headers,
                timeout=60,
                files={
                    "video": ("v.mp4", fh, "video/mp4"),
                    "manifest": ("m.json", json.dumps(make_manifest(until="ingest"))),
                },
            )
        assert resp.status_code == 503, resp.text
    finally:
        stop_process(server.process)
    with runtime.session() as s:
        from sqlalchemy import func, select

        from services.store.models import Job

        assert (
            s.scalar(select(func.count()).select_from(Job).where(Job.tenant_id == tenant.tenant_id))
            == 0
        )
    assert runtime.store.list(f"uploads/{tenant.tenant_id}/") == []
