"""The dashboard's sign-in session: a signed, expiring cookie holding the tenant id, the API
key's id (revoking the key ends the session) and a nonce the CSRF tokens are bound to; never
the key itself."""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from dataclasses import dataclass
from functools import lru_cache

from itsdangerous import BadSignature, URLSafeSerializer

from services.settings import Settings

SESSION_COOKIE = "dream_session"
# Double-submit token of the sign-in form (there is no session to bind it to yet).
LOGIN_CSRF_COOKIE = "dream_login_csrf"
_SALT = "dream.ui.session.v1"


@dataclass(frozen=True)
class UiSession:
    """A verified session: whose it is, which key opened it, until when (Unix seconds)."""

    tenant_id: str
    key_id: str
    nonce: str
    expires_at: int


class SessionSigner:
    """Issues and verifies session cookies and the CSRF tokens bound to them."""

    def __init__(self, secret: str, ttl_s: int) -> None:
        self._secret = secret.encode()
        self._serializer = URLSafeSerializer(
            secret, salt=_SALT, signer_kwargs={"digest_method": hashlib.sha256}
        )
        self.ttl_s = ttl_s

    def issue(
        self, *, tenant_id: str, key_id: str, now: float | None = None
    ) -> tuple[str, UiSession]:
        """A new session and its cookie value."""
        now = time.time() if now is None else now
        session = UiSession(tenant_id, key_id, secrets.token_urlsafe(16), int(now) + self.ttl_s)
        value = self._serializer.dumps(
            {
                "t": session.tenant_id,
                "k": session.key_id,
                "n": session.nonce,
                "e": session.expires_at,
            }
        )
        return value, session

    def read(self, value: str | None, *, now: float | None = None) -> UiSession | None:
        """The session in a cookie value; None when it is missing, tampered with, malformed or
        expired. Whether its key is still active is the caller's check (it needs the database)."""
        if not value:
            return None
        try:
            data = self._serializer.loads(value)
            session = UiSession(str(data["t"]), str(data["k"]), str(data["n"]), int(data["e"]))
        except (BadSignature, KeyError, TypeError, ValueError):
            return None
        now = time.time() if now is None else now
        return session if session.expires_at > now else None

    def csrf_token(self, session: UiSession) -> str:
        """The token every POST form of this session carries (HMAC of the session's nonce)."""
        return hmac.new(self._secret, b"csrf:" + session.nonce.encode(), hashlib.sha256).hexdigest()

    def csrf_ok(self, session: UiSession, token: str | None) -> bool:
        return bool(token) and hmac.compare_digest(self.csrf_token(session), token)


@lru_cache(maxsize=1)
def _development_secret() -> str:
    """One random secret per process: development sessions end when the API restarts."""
    return secrets.token_urlsafe(32)


def session_signer(settings: Settings) -> SessionSigner | None:
    """The signer from DREAM_SESSION_SECRET; a per-process random secret in development; None
    (sign-in refused) outside development without a secret."""
    if settings.session_secret is not None:
        return SessionSigner(settings.session_secret.get_secret_value(), settings.session_ttl_s)
    if settings.env == "development":
        return SessionSigner(_development_secret(), settings.session_ttl_s)
    return None


def new_login_csrf() -> str:
    return secrets.token_urlsafe(24)


def login_csrf_ok(cookie: str | None, form: str | None) -> bool:
    return bool(cookie) and bool(form) and hmac.compare_digest(cookie, form)
