"""Webhooks against real Postgres, Redis and MinIO, an API process and worker processes: a job
that succeeds reaches a loopback receiver signed as Standard Webhooks, a receiver that fails
twice gets the event on the third try (two workers, no duplicate sends), the delivery log, and
clear answers to bad input (private address, unknown event, another tenant's endpoint)."""

from __future__ import annotations

import time

import httpx
import pytest
from standardwebhooks import Webhook

from services.core.secretbox import is_sealed
from services.store.models import WebhookEndpoint
from tests.factories.webhook_receiver import webhook_receiver
from tests.integration.conftest import start_api, stop_process, wait_for
from tests.integration.helpers import job_finished, node, submit_dag

ALLOW = {"DREAM_WEBHOOK_ALLOW_PRIVATE": "true"}
FAST_DELIVERY = {
    **ALLOW,
    "DREAM_WEBHOOK_BACKOFF_S": "[0.5, 1.0]",
    "DREAM_WEBHOOK_POLL_INTERVAL_S": "0.2",
}


@pytest.fixture(scope="module")
def permissive_api(settings, tmp_path_factory):
    """An API process whose operator allows loopback targets (the receiver runs here)."""
    server = start_api(tmp_path_factory.mktemp("api-webhooks"), **ALLOW)
    yield server
    stop_process(server.process)


def create_webhook(api, tenant, url: str, events=("job.succeeded",)) -> httpx.Response:
    return httpx.post(
        f"{api.url}/v1/webhooks",
        headers=tenant.headers,
        json={"url": url, "events": list(events)},
        timeout=10,
    )


def deliveries(api, tenant, endpoint_id: str) -> list[dict]:
    response = httpx.get(
        f"{api.url}/v1/webhooks/{endpoint_id}/deliveries", headers=tenant.headers, timeout=10
    )
    assert response.status_code == 200, response.text
    return response.json()["items"]


def test_job_succeeded_reaches_the_receiver_and_verifies(
    permissive_api, runtime, workers, make_tenant, small_video
):
    tenant = make_tenant()
    with webhook_receiver([204]) as receiver:
        created = create_webhook(permissive_api, tenant, receiver.url)
        assert created.status_code == 201, created.text
        endpoint = created.json()
        assert endpoint["secret"].startswith("whsec_")
        listed = httpx.get(f"{permissive_api.url}/v1/webhooks", headers=tenant.headers).json()
        assert [e["id"] for e in listed["items"]] == [endpoint["id"]]
        assert "secret" not in listed["items"][0]  # shown once, at creation
        with runtime.session() as s:  # stored sealed (DREAM_SECRETS_KEY), never in clear
            stored = s.get(WebhookEndpoint, endpoint["id"]).secret
        assert is_sealed(stored) and endpoint["secret"] not in stored

        workers.start("tamp", "wh1", **FAST_DELIVERY)
        job_id = submit_dag(runtime, tenant.tenant_id, small_video, [node("debug_fanout", 2)])
        job = wait_for(lambda: job_finished(runtime, job_id), timeout=120, what="job")
        assert job.status == "succeeded", job.error
        wait_for(lambda: receiver.requests, timeout=30, what="the webhook to arrive")

    [got] = receiver.requests
    payload = Webhook(endpoint["secret"]).verify(got.body, got.headers)
    assert payload["type"] == "job.succeeded"
    assert payload["data"]["job_id"] == job_id and payload["data"]["status"] == "succeeded"
    [delivery] = wait_for(
        lambda: [
            d
            for d in deliveries(permissive_api, tenant, endpoint["id"])
            if d["status"] == "succeeded"
        ],
        timeout=10,
        what="the delivery to be recorded",
    )
    assert delivery["event_id"] == got.headers["webhook-id"]
    assert [a["status_code"] for a in delivery["attempts_log"]] == [204]
    assert delivery["attempts_log"][0]["address"] == "127.0.0.1"


def test_receiver_failing_twice_gets_the_event_on_the_third_try(
    permissive_api, runtime, workers, make_tenant, small_video
):
    tenant = make_tenant()
    with webhook_receiver([500, 500, 200]) as receiver:
        endpoint = create_webhook(permissive_api, tenant, receiver.url).json()
        # Two workers poll the same outbox: SKIP LOCKED claims keep each attempt single.
        workers.start("tamp", "wh2", **FAST_DELIVERY)
        workers.start("tamp", "wh3", **FAST_DELIVERY)
        job_id = submit_dag(runtime, tenant.tenant_id, small_video, [node("debug_fanout", 1)])
        wait_for(lambda: len(receiver.requests) >= 3, timeout=120, what="three attempts")
        time.sleep(2.0)  # time for a duplicate or a fourth send to show
        requests = list(receiver.requests)

    assert len(requests) == 3
    for r in requests:
        assert Webhook(endpoint["secret"]).verify(r.body, r.headers)["data"]["job_id"] == job_id
    assert len({r.headers["webhook-id"] for r in requests}) == 1
    [delivery] = deliveries(permissive_api, tenant, endpoint["id"])
    assert delivery["status"] == "succeeded" and delivery["attempts"] == 3
    log = delivery["attempts_log"]
    assert [a["status_code"] for a in log] == [500, 500, 200]
    assert [a["error"] for a in log] == ["HTTP 500", "HTTP 500", None]
    assert log[0]["next_attempt_at"] and log[1]["next_attempt_at"] and not log[2]["next_attempt_at"]


@pytest.mark.parametrize(
    ("url", "shown"),
    [
        ("http://127.0.0.1:8080/hook", "127.0.0.1"),
        ("http://localhost:8080/hook", "127.0.0.1"),  # a name resolving to loopback
        ("http://169.254.169.254/latest/meta-data", "169.254.169.254"),
        ("http://10.1.2.3/hook", "10.1.2.3"),
        ("http://[::1]:8080/hook", "::1"),
        ("http://[::ffff:192.168.0.1]/hook", "::ffff:c0a8:1"),
    ],
)
def test_private_address_is_refused_when_not_allowed(api, make_tenant, url, shown):
    tenant = make_tenant()
    response = create_webhook(api, tenant, url)
    assert response.status_code == 422, response.text
    assert f"resolves to a private address ({shown}" in response.json()["detail"]
    assert httpx.get(f"{api.url}/v1/webhooks", headers=tenant.headers).json()["items"] == []


def test_bad_input_and_tenant_isolation(permissive_api, make_tenant):
    owner, other = make_tenant(), make_tenant()
    bad = create_webhook(permissive_api, owner, "http://127.0.0.1:9/x", ["job.exploded"])
    assert bad.status_code == 422
    detail = bad.json()["detail"]
    assert "'job.exploded'" in detail
    assert all(e in detail for e in ("job.succeeded", "job.failed", "dataset.published"))
    assert create_webhook(permissive_api, owner, "ftp://example.com/x").status_code == 422

    endpoint = create_webhook(permissive_api, owner, "http://127.0.0.1:9/x").json()
    base = f"{permissive_api.url}/v1/webhooks/{endpoint['id']}"
    assert httpx.get(base + "/deliveries", headers=other.headers).status_code == 404
    assert httpx.delete(base, headers=other.headers).status_code == 404
    assert httpx.get(base + "/deliveries", headers=owner.headers).status_code == 200
    assert httpx.delete(base, headers=owner.headers).status_code == 204
    assert httpx.get(base + "/deliveries", headers=owner.headers).status_code == 404
    assert httpx.get(base + "/deliveries").status_code == 401
