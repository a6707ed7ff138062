"""Unit tests of webhook events and delivery (services/workers/webhooks.py) on an embedded
runtime (SQLite in tmp_path) with a real loopback receiver: the outbox row commits with the
job's terminal state, deliveries verify with standardwebhooks, retries follow the schedule, and
the URL guard runs again at delivery time."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from sqlalchemy import select
from standardwebhooks import Webhook, WebhookVerificationError

from services.core.costs import machine_costs
from services.core.dag import DagNode, Queue
from services.core.manifest import parse_manifest
from services.core.secretbox import is_sealed
from services.store import repo
from services.store.models import StageRun, WebhookDelivery, WebhookEndpoint
from services.workers import orchestrator as orch
from services.workers.executor import local_tenant_id, open_embedded
from services.workers.submission import UploadedVideo, sha256_of_file, submit_job
from services.workers.webhooks import (
    deliver_due,
    endpoint_signing_secret,
    new_endpoint_secret,
    seal_endpoint_secret,
)
from tests.factories.manifest import make_manifest
from tests.factories.webhook_receiver import webhook_receiver


@pytest.fixture
def rt(tmp_path: Path):
    return open_embedded(
        tmp_path / "rt",
        webhook_allow_private=True,
        webhook_backoff_s=[0.2, 0.4],
        webhook_timeout_s=5,
    )


def add_endpoint(rt, url: str, events=("job.succeeded", "job.failed")) -> tuple[str, str]:
    secret = new_endpoint_secret()
    with rt.session() as s:
        endpoint = repo.create_webhook_endpoint(
            s, tenant_id=local_tenant_id(rt), url=url, events=list(events), secret=secret
        )
        return endpoint.id, secret


def run_one_stage_job(rt, small_video: Path, *, fail: bool = False) -> str:
    """A one-shard job driven through the orchestrator to its terminal state."""
    result = submit_job(
        rt,
        tenant_id=local_tenant_id(rt),
        manifest=parse_manifest(make_manifest()),
        video=UploadedVideo(
            small_video, small_video.name, small_video.stat().st_size, sha256_of_file(small_video)
        ),
        enqueue=lambda refs: None,
        dag=[DagNode("a", Queue.TAMP, (), 1)],
    )
    with rt.session() as s:
        rid = s.scalar(select(StageRun.id).where(StageRun.job_id == result.job_id))
        orch.claim_shard(s, stage_run_id=rid, worker_id="w", lease_s=60, max_deliveries=3)
    with rt.session() as s:
        common = {"stage_run_id": rid, "attempt": 1, "costs": machine_costs(1.0, 0.5, "cpu")}
        if fail:
            orch.fail_shard(
                s, **common, reason="boom", wall_s=1.0, cpu_s=0.5, available=frozenset({"a"})
            )
        else:
            orch.complete_shard(
                s,
                **common,
                worker_id="w",
                artifacts=[],
                metrics={},
                wall_s=1.0,
                cpu_s=0.5,
                available=frozenset({"a"}),
            )
    return result.job_id


def deliveries(rt) -> list[WebhookDelivery]:
    with rt.session() as s:
        return list(s.scalars(select(WebhookDelivery).order_by(WebhookDelivery.id)).all())


def test_success_writes_one_outbox_row_per_subscribed_endpoint(rt, small_video):
    add_endpoint(rt, "http://127.0.0.1:9/a")
    add_endpoint(rt, "http://127.0.0.1:9/b", events=["dataset.published"])
    job_id = run_one_stage_job(rt, small_video)
    [row] = deliveries(rt)
    assert (row.event_type, row.status, row.attempts) == ("job.succeeded", "pending", 0)
    assert row.payload["type"] == "job.succeeded"
    assert row.payload["data"]["job_id"] == job_id and row.payload["data"]["status"] == "succeeded"


def test_failure_emits_job_failed_with_the_reason(rt, small_video):
    add_endpoint(rt, "http://127.0.0.1:9/a")
    run_one_stage_job(rt, small_video, fail=True)
    [row] = deliveries(rt)
    assert row.event_type == "job.failed" and "boom" in row.payload["data"]["error"]


def test_delivery_is_signed_and_verifies_with_standardwebhooks(rt, small_video):
    with webhook_receiver([204]) as receiver:
        # By name: the connection goes to the checked address with the name as Host.
        _, secret = add_endpoint(rt, receiver.url_for("localhost"))
        job_id = run_one_stage_job(rt, small_video)
        assert deliver_due(rt.settings) == 1
    [got] = receiver.requests
    payload = Webhook(secret).verify(got.body, got.headers)
    assert payload["type"] == "job.succeeded" and payload["data"]["job_id"] == job_id
    assert got.headers["Host"] == f"localhost:{receiver.port}"
    with pytest.raises(WebhookVerificationError):
        Webhook(new_endpoint_secret()).verify(got.body, got.headers)
    tampered = json.dumps({**payload, "type": "job.failed"}).encode()
    with pytest.raises(WebhookVerificationError):
        Webhook(secret).verify(tampered, got.headers)
    [row] = deliveries(rt)
    assert (row.status, row.attempts, row.last_status_code) == ("succeeded", 1, 204)
    assert row.attempts_log[0]["address"] == "127.0.0.1"
    assert deliver_due(rt.settings) == 0  # delivered once


def test_two_500s_then_success_on_the_third_try_with_backoff(rt, small_video):
    with webhook_receiver([500, 500, 200]) as receiver:
        _, secret = add_endpoint(rt, receiver.url)
        run_one_stage_job(rt, small_video)
        assert deliver_due(rt.settings) == 1
        assert deliver_due(rt.settings) == 0  # not due before its backoff (0.2 s)
        time.sleep(0.3)
        assert deliver_due(rt.settings) == 1
        time.sleep(0.5)
        assert deliver_due(rt.settings) == 1
    [row] = deliveries(rt)
    assert (row.status, row.attempts, row.last_status_code) == ("succeeded", 3, 200)
    log = row.attempts_log
    assert [e["status_code"] for e in log] == [500, 500, 200]
    assert log[0]["error"] == "HTTP 500" and log[0]["next_attempt_at"] is not None
    assert log[2]["next_attempt_at"] is None
    ids = {r.headers["webhook-id"] for r in receiver.requests}
    assert len(ids) == 1  # the same message id on every retry (receivers deduplicate by it)
    for r in receiver.requests:
        Webhook(secret).verify(r.body, r.headers)


def test_delivery_gives_up_after_the_deadline(tmp_path, small_video):
    rt = open_embedded(
        tmp_path / "short",
        webhook_allow_private=True,
        webhook_backoff_s=[0.2],
        webhook_give_up_after_s=0.5,
    )
    with webhook_receiver([503]) as receiver:
        add_endpoint(rt, receiver.url)
        run_one_stage_job(rt, small_video)
        deadline = time.monotonic() + 10
        while deliveries(rt)[0].status != "failed" and time.monotonic() < deadline:
            deliver_due(rt.settings)
            time.sleep(0.1)
    [row] = deliveries(rt)
    assert row.status == "failed" and "gave up after" in row.last_error
    assert row.attempts == len(receiver.requests) >= 2


def test_redirects_are_not_followed(rt, small_video):
    with webhook_receiver([302], redirect_to="http://127.0.0.1:9/elsewhere") as receiver:
        add_endpoint(rt, receiver.url)
        run_one_stage_job(rt, small_video)
        deliver_due(rt.settings)
    [row] = deliveries(rt)
    assert (row.status, row.last_status_code, row.last_error) == ("pending", 302, "HTTP 302")
    assert len(receiver.requests) == 1


def test_private_address_is_refused_again_at_delivery_time(tmp_path, small_video):
    """The endpoint was accepted earlier (say its name resolved publicly then); at delivery the
    name resolves to loopback, and nothing is sent."""
    rt = open_embedded(tmp_path / "strict", webhook_backoff_s=[0.2])
    with webhook_receiver([200]) as receiver:
        add_endpoint(rt, receiver.url_for("localhost"))
        run_one_stage_job(rt, small_video)
        assert deliver_due(rt.settings) == 1
    assert receiver.requests == []
    [row] = deliveries(rt)
    assert row.status == "pending" and row.last_status_code is None
    assert "resolves to a private address (127.0.0.1: loopback)" in row.last_error


def test_deleting_an_endpoint_gives_up_its_pending_deliveries(rt, small_video):
    endpoint_id, _ = add_endpoint(rt, "http://127.0.0.1:9/a")
    run_one_stage_job(rt, small_video)
    with rt.session() as s:
        endpoint = repo.get_webhook_endpoint(
            s, tenant_id=local_tenant_id(rt), endpoint_id=endpoint_id
        )
        repo.disable_webhook_endpoint(s, endpoint=endpoint)
    [row] = deliveries(rt)
    assert (row.status, row.last_error) == ("failed", "endpoint deleted")
    assert deliver_due(rt.settings) == 0
    run_one_stage_job(rt, small_video)
    assert len(deliveries(rt)) == 1  # a deleted endpoint gets no new events


# --- signing secrets at rest (issue 18): sealed with DREAM_SECRETS_KEY --------------------------


def add_sealed_endpoint(rt, url: str) -> tuple[str, str]:
    """As the API creates one: the column holds the sealed token, the caller the plaintext."""
    secret = new_endpoint_secret()
    with rt.session() as s:
        endpoint = repo.create_webhook_endpoint(
            s,
            tenant_id=local_tenant_id(rt),
            url=url,
            events=["job.succeeded"],
            secret=seal_endpoint_secret(rt.settings, secret),
        )
        return endpoint.id, secret


def stored_secret(rt, endpoint_id: str) -> str:
    with rt.session() as s:
        return s.get(WebhookEndpoint, endpoint_id).secret


def test_a_sealed_secret_is_not_stored_in_clear_and_still_signs(rt, small_video):
    with webhook_receiver([204]) as receiver:
        endpoint_id, secret = add_sealed_endpoint(rt, receiver.url)
        run_one_stage_job(rt, small_video)
        assert deliver_due(rt.settings) == 1
    stored = stored_secret(rt, endpoint_id)
    assert is_sealed(stored) and secret not in stored and len(stored) <= 128  # String(128)
    [got] = receiver.requests
    assert Webhook(secret).verify(got.body, got.headers)["type"] == "job.succeeded"


def test_a_plaintext_secret_from_before_sealing_is_read_and_sealed_in_place(rt, small_video):
    with webhook_receiver([204]) as receiver:
        endpoint_id, secret = add_endpoint(rt, receiver.url)  # stored in clear, as before
        assert stored_secret(rt, endpoint_id) == secret
        run_one_stage_job(rt, small_video)
        assert deliver_due(rt.settings) == 1
    [got] = receiver.requests
    Webhook(secret).verify(got.body, got.headers)
    stored = stored_secret(rt, endpoint_id)
    assert is_sealed(stored) and secret not in stored
    assert endpoint_signing_secret(rt.settings, _endpoint(rt, endpoint_id)) == secret


def _endpoint(rt, endpoint_id: str) -> WebhookEndpoint:
    with rt.session() as s:
        endpoint = s.get(WebhookEndpoint, endpoint_id)
        s.expunge(endpoint)
        return endpoint


def test_another_secrets_key_sends_nothing_and_records_why(tmp_path, small_video):
    first = open_embedded(tmp_path / "rt", webhook_allow_private=True, secrets_key="a" * 32)
    with webhook_receiver([204]) as receiver:
        add_sealed_endpoint(first, receiver.url)
        run_one_stage_job(first, small_video)
        other = open_embedded(tmp_path / "rt", webhook_allow_private=True, secrets_key="b" * 32)
        assert deliver_due(other.settings) == 1
    assert receiver.requests == []  # never sent unsigned or signed with a wrong secret
    [row] = deliveries(other)
    assert row.status == "pending" and "DREAM_SECRETS_KEY" in row.attempts_log[0]["error"]


def test_production_without_a_secrets_key_cannot_seal(rt):
    production = rt.settings.model_copy(update={"env": "production", "secrets_key": None})
    with pytest.raises(RuntimeError, match="DREAM_SECRETS_KEY"):
        seal_endpoint_secret(production, new_endpoint_secret())
