"""Settings refuse placeholder credentials in production (issue 18 item 8): the broker's Redis
password, the S3 access key, the secrets key and, with the LLM translator, its key, besides the
secrets that every non-development environment checks."""

from __future__ import annotations

import pytest

from services.settings import Settings

GOOD = {
    "env": "production",
    "database_url": "postgresql+psycopg://dream:Zq8-real@db:5432/dream",
    "broker_url": "redis://:Hk2-real@redis:6379/0",
    "s3_endpoint": "minio:9000",
    "s3_access_key": "dream-service",
    "s3_secret_key": "Lw9-real-secret",
    "secrets_key": "Pq4-a-real-secrets-key-of-32-chars-or-more",
}


def test_real_credentials_pass():
    Settings(**GOOD)
    Settings(**GOOD, taskspec_translator="llm", llm_api_key="sk-real-key")
    Settings(**{**GOOD, "broker_url": "memory://"})  # not Redis: no password to check


@pytest.mark.parametrize(
    ("override", "named"),
    [
        ({"broker_url": "redis://redis:6379/0"}, "DREAM_BROKER_URL"),
        ({"broker_url": "rediss://:change-me@redis:6380/0"}, "DREAM_BROKER_URL"),
        ({"s3_access_key": "minioadmin"}, "DREAM_S3_ACCESS_KEY"),
        ({"s3_access_key": ""}, "DREAM_S3_ACCESS_KEY"),
        ({"secrets_key": None}, "DREAM_SECRETS_KEY"),
        ({"secrets_key": "change-me"}, "DREAM_SECRETS_KEY"),
        ({"secrets_key": "too-short-for-a-key"}, "DREAM_SECRETS_KEY"),
        ({"taskspec_translator": "llm"}, "DREAM_LLM_API_KEY"),
        ({"taskspec_translator": "llm", "llm_api_key": "changeme"}, "DREAM_LLM_API_KEY"),
    ],
)
def test_a_placeholder_credential_is_refused_in_production(override, named):
    with pytest.raises(ValueError, match=named):
        Settings(**{**GOOD, **override})


def test_development_and_test_keep_their_defaults():
    # The broker and S3 access key checks are production's: local servers run without them.
    Settings(**{**GOOD, "env": "test", "broker_url": "redis://127.0.0.1:6379/0"})
    Settings(env="development")


def test_a_presign_key_comes_as_a_pair():
    Settings(s3_presign_access_key="reader", s3_presign_secret_key="reader-secret")
    with pytest.raises(ValueError, match="DREAM_S3_PRESIGN_SECRET_KEY"):
        Settings(s3_presign_access_key="reader")
