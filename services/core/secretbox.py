"""Secrets kept encrypted at rest: AES-256-GCM under a key derived from one configured string,
as short printable tokens that fit the columns the plaintext used to fill."""

from __future__ import annotations

import base64
import binascii
import os

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

SEALED_PREFIX = "aesgcm1:"
# Only ever used where DREAM_ENV is not production (the settings refuse production without a key
# of its own): anyone who reads this file can open what it sealed.
DEVELOPMENT_KEY_MATERIAL = "dream development secrets key: NOT SECRET, never for production"
_NONCE_BYTES = 12


class SealedSecretError(ValueError):
    """A sealed token that does not open under this key (another key, or damaged)."""


def is_sealed(value: str) -> bool:
    """True for a token `SecretBox.seal` wrote; False for a plaintext stored before sealing."""
    return value.startswith(SEALED_PREFIX)


class SecretBox:
    """Seals and opens short strings. `context` (e.g. "webhook_endpoints.secret") is bound as
    associated data, so a token copied into another column or purpose does not open."""

    def __init__(self, key_material: str) -> None:
        if not key_material:
            raise ValueError("SecretBox needs non-empty key material")
        key = HKDF(
            algorithm=hashes.SHA256(), length=32, salt=None, info=b"dream secretbox v1"
        ).derive(key_material.encode())
        self._aead = AESGCM(key)

    def seal(self, plaintext: str, *, context: str) -> str:
        """A fresh random nonce each call: sealing the same value twice gives two tokens.
        Length: len(prefix) + ceil((12 + len(plaintext) + 16) * 4 / 3) characters."""
        nonce = os.urandom(_NONCE_BYTES)
        sealed = self._aead.encrypt(nonce, plaintext.encode(), context.encode())
        return SEALED_PREFIX + base64.urlsafe_b64encode(nonce + sealed).decode().rstrip("=")

    def open(self, token: str, *, context: str) -> str:
        """The plaintext of a sealed token; SealedSecretError when it was sealed under another
        key or context, or is not a sealed token at all."""
        if not is_sealed(token):
            raise SealedSecretError("not a sealed secret")
        body = token[len(SEALED_PREFIX) :]
        try:
            raw = base64.b64decode(body + "=" * (-len(body) % 4), altchars=b"-_", validate=True)
        except (binascii.Error, ValueError):
            raise SealedSecretError("sealed secret is not valid base64") from None
        if len(raw) < _NONCE_BYTES + 16:
            raise SealedSecretError("sealed secret is truncated")
        try:
            plain = self._aead.decrypt(raw[:_NONCE_BYTES], raw[_NONCE_BYTES:], context.encode())
        except InvalidTag:
            raise SealedSecretError(
                "sealed secret does not open under this key (was DREAM_SECRETS_KEY changed?)"
            ) from None
        return plain.decode()
