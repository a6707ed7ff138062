"""SecretBox (services/core/secretbox.py): sealed tokens open under the same key and context
only, each seal is fresh, and damaged or foreign tokens are refused with a typed error."""

from __future__ import annotations

import pytest

from services.core.secretbox import SEALED_PREFIX, SealedSecretError, SecretBox, is_sealed

SECRET = "whsec_" + "A" * 44  # the shape of a Standard Webhooks secret (50 characters)
CONTEXT = "webhook_endpoints.secret"


def test_a_sealed_secret_opens_under_the_same_key_and_context():
    box = SecretBox("k" * 32)
    token = box.seal(SECRET, context=CONTEXT)
    assert is_sealed(token) and token.startswith(SEALED_PREFIX) and SECRET not in token
    assert len(token) == len(SEALED_PREFIX) + 104  # 12 + 50 + 16 bytes, base64 without padding
    assert box.open(token, context=CONTEXT) == SECRET
    assert SecretBox("k" * 32).open(token, context=CONTEXT) == SECRET  # the key is derived


def test_each_seal_uses_a_fresh_nonce():
    box = SecretBox("k" * 32)
    assert box.seal(SECRET, context=CONTEXT) != box.seal(SECRET, context=CONTEXT)


@pytest.mark.parametrize(
    ("key", "context", "mangle", "message"),
    [
        ("other" * 8, CONTEXT, None, "does not open under this key"),
        ("k" * 32, "another.column", None, "does not open under this key"),
        ("k" * 32, CONTEXT, lambda t: t[:-2] + ("AA" if t[-2:] != "AA" else "BB"), "does not open"),
        ("k" * 32, CONTEXT, lambda t: t[:20], "truncated"),
        ("k" * 32, CONTEXT, lambda t: t.replace(SEALED_PREFIX, ""), "not a sealed secret"),
        ("k" * 32, CONTEXT, lambda t: SEALED_PREFIX + "!!!!" * 30, "not valid base64"),
    ],
)
def test_a_foreign_or_damaged_token_is_refused(key, context, mangle, message):
    token = SecretBox("k" * 32).seal(SECRET, context=CONTEXT)
    if mangle is not None:
        token = mangle(token)
    with pytest.raises(SealedSecretError, match=message):
        SecretBox(key).open(token, context=context)


def test_empty_key_material_is_misuse():
    with pytest.raises(ValueError):
        SecretBox("")
