"""Unit tests of the dashboard's session cookie and CSRF tokens (services/api/dashboard/
session.py): round trip, tampering, expiry, another secret, and what the cookie holds."""

from __future__ import annotations

import base64
import json

import pytest

from services.api.dashboard.session import SessionSigner, login_csrf_ok, session_signer
from services.settings import Settings

SECRET = "s" * 40


def test_a_cookie_round_trips_and_holds_no_key():
    signer = SessionSigner(SECRET, ttl_s=600)
    value, session = signer.issue(tenant_id="tenant1", key_id="key1", now=1000.0)
    assert signer.read(value, now=1001.0) == session
    assert session.expires_at == 1600
    payload = json.loads(base64.urlsafe_b64decode(value.split(".")[0] + "=="))
    assert set(payload) == {"t", "k", "n", "e"}  # tenant, key id, nonce, expiry; no API key
    assert payload["t"] == "tenant1" and payload["k"] == "key1"


def test_a_tampered_cookie_is_refused():
    signer = SessionSigner(SECRET, ttl_s=600)
    value, _ = signer.issue(tenant_id="tenant1", key_id="key1", now=1000.0)
    body, _, signature = value.partition(".")
    forged = (
        base64.urlsafe_b64encode(
            json.dumps({"t": "tenant2", "k": "key1", "n": "x", "e": 9_999_999_999}).encode()
        )
        .decode()
        .rstrip("=")
    )
    assert signer.read(f"{forged}.{signature}", now=1001.0) is None
    flipped = ("A" if signature[0] != "A" else "B") + signature[1:]
    assert signer.read(f"{body}.{flipped}", now=1001.0) is None
    assert signer.read("garbage", now=1001.0) is None
    assert signer.read("", now=1001.0) is None


def test_an_expired_cookie_is_refused():
    signer = SessionSigner(SECRET, ttl_s=600)
    value, _ = signer.issue(tenant_id="tenant1", key_id="key1", now=1000.0)
    assert signer.read(value, now=1599.0) is not None
    assert signer.read(value, now=1600.0) is None


def test_another_secret_does_not_verify():
    value, _ = SessionSigner(SECRET, ttl_s=600).issue(tenant_id="t", key_id="k", now=1000.0)
    assert SessionSigner("o" * 40, ttl_s=600).read(value, now=1001.0) is None


def test_csrf_tokens_are_bound_to_the_session():
    signer = SessionSigner(SECRET, ttl_s=600)
    _, one = signer.issue(tenant_id="t", key_id="k")
    _, two = signer.issue(tenant_id="t", key_id="k")
    assert signer.csrf_ok(one, signer.csrf_token(one))
    assert not signer.csrf_ok(one, signer.csrf_token(two))
    assert not signer.csrf_ok(one, "")
    assert not signer.csrf_ok(one, None)
    assert login_csrf_ok("abc", "abc") and not login_csrf_ok("abc", "abd")
    assert not login_csrf_ok(None, "") and not login_csrf_ok("", "")


def test_the_secret_comes_from_settings_and_placeholders_are_refused():
    assert session_signer(Settings(env="development", session_secret=None)) is not None
    assert session_signer(Settings(env="test", session_secret=None)) is None  # refused
    production = Settings(
        env="production",
        session_secret=SECRET,
        broker_url="redis://:r3al-pass@127.0.0.1:6379/0",
        secrets_key="x" * 32,
    )  # production also needs a real broker password and secrets key (tests/unit/test_settings.py)
    assert session_signer(production) is not None
    for placeholder in ("change-me", "secret", "short"):
        with pytest.raises(ValueError, match="DREAM_SESSION_SECRET"):
            Settings(env="production", session_secret=placeholder)
