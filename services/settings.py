"""The one settings class (environment variables prefixed DREAM_), built lazily by
get_settings()."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy.engine import make_url

# Values that must never reach a non-development deployment.
_PLACEHOLDER_SECRETS = {"", "change-me", "changeme", "minioadmin", "password", "secret", "dream"}


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DREAM_", extra="ignore")

    env: Literal["development", "test", "production"] = "development"

    # Records. SQLite (embedded mode) or Postgres (postgresql+psycopg://...).
    database_url: str = "sqlite:///./.dream/dream.db"
    # Messages. Redis URL; "memory://" only for the embedded executor (which does not use it).
    broker_url: str = "redis://127.0.0.1:6379/0"

    # Object store: S3 endpoint (host:port) or, when unset, a local directory.
    s3_endpoint: str | None = None
    s3_access_key: str = ""
    s3_secret_key: SecretStr = SecretStr("")
    s3_bucket: str = "dream"
    s3_secure: bool = False
    s3_region: str | None = None
    # Presigned download URLs: signed with this key pair (a read-only service account, not the
    # store's own credentials) and naming the endpoint clients reach; each unset: the store's.
    s3_presign_access_key: str = ""
    s3_presign_secret_key: SecretStr = SecretStr("")
    s3_public_endpoint: str | None = None  # host:port, no scheme
    s3_public_secure: bool | None = None  # https for the public endpoint; unset: DREAM_S3_SECURE
    store_dir: Path = Path("./.dream/store")

    # Uploads.
    max_upload_bytes: int = Field(default=2 * 1024**3, gt=0)
    max_manifest_bytes: int = Field(default=1024**2, gt=0)
    upload_tmp_dir: Path | None = None
    # Hostile uploads: limits read from headers before decoding; the probe runs in a child
    # process bounded in time and address space; uploads in flight per tenant per API process.
    max_video_pixels: int = Field(default=4096 * 4096, gt=0)
    max_video_duration_s: float = Field(default=1800.0, gt=0)
    max_video_frames: int = Field(default=108_000, gt=0)
    max_still_pixels: int = Field(default=50_000_000, gt=0)
    probe_timeout_s: float = Field(default=30.0, gt=0)
    probe_memory_bytes: int = Field(default=1024**3, ge=256 * 1024**2)
    max_concurrent_uploads_per_tenant: int = Field(default=4, ge=1)
    # Object meshes uploaded with a job (object_mesh.<name>): limits read before loading.
    max_mesh_bytes: int = Field(default=64 * 1024**2, gt=0)
    max_mesh_triangles: int = Field(default=500_000, gt=0)
    max_mesh_vertices: int = Field(default=500_000, gt=0)
    max_mesh_texture_pixels: int = Field(default=4096 * 4096, gt=0)
    presign_expiry_s: int = Field(default=3600, ge=60, le=7 * 24 * 3600)
    # Batches (POST /v1/batches): more lines is a 413 before any job is made; so is a bigger body.
    max_batch_lines: int = Field(default=1000, gt=0)
    max_batch_bytes: int = Field(default=64 * 1024**2, gt=0)

    # Orchestration.
    lease_s: float = Field(
        default=120.0, gt=0, description="a running shard's lease; renewed at 1/3"
    )
    max_deliveries: int = Field(default=3, ge=1, description="claims of one shard before FAILED")
    max_transient_retries: int = Field(default=5, ge=0)
    reconcile_interval_s: float = Field(default=15.0, ge=0, description="0 disables the thread")
    staging_sweep_s: float = Field(
        default=600.0,
        ge=0,
        description="how often the reconciler deletes finished jobs' leftover attempt staging",
    )
    requeue_stale_queued_s: float = Field(default=300.0, gt=0)
    visibility_timeout_s: int = Field(default=7200, gt=0)
    # Fairness: shards of one tenant in one queue handed to the broker at a time; the rest wait
    # in Postgres (pending) and are released as these finish.
    max_inflight_shards: int = Field(default=32, ge=1)
    # Tenant limits: defaults for every tenant; `dream admin set-limits` overrides them per tenant.
    tenant_max_demos_per_job: int = Field(default=100_000, ge=1)
    tenant_max_shards_per_job: int = Field(default=5_000, ge=1)
    tenant_max_running_jobs: int = Field(default=100, ge=1)
    tenant_max_queued_shards: int = Field(default=50_000, ge=1)
    tenant_max_machine_s_per_day: float = Field(default=30 * 86_400.0, gt=0)
    extra_stage_modules: str = Field(
        default="", description="comma-separated modules whose import registers more stages"
    )

    # Task specification.
    taskspec_translator: Literal["offline", "llm"] = "offline"
    llm_base_url: str = "https://api.openai.com/v1"
    llm_model: str = "gpt-4o-mini"
    llm_api_key: SecretStr | None = None
    llm_timeout_s: float = Field(default=30.0, gt=0)
    llm_max_attempts: int = Field(default=4, ge=1, le=10)

    # Caches of derived files (converted robots, convex decompositions).
    cache_dir: Path | None = Field(default=None, description="default ~/.cache/dream")

    # Webhooks. Callbacks to loopback / private / link-local addresses are refused unless allowed.
    webhook_allow_private: bool = False
    webhook_backoff_s: list[float] = Field(
        default=[5, 30, 120, 600, 1800, 3600],
        min_length=1,
        description="wait before retry n (JSON list); the last value repeats until the deadline",
    )
    webhook_give_up_after_s: float = Field(default=24 * 3600, gt=0)
    webhook_timeout_s: float = Field(default=10.0, gt=0, description="one delivery attempt")
    webhook_poll_interval_s: float = Field(
        default=2.0, ge=0, description="workers' delivery loop; 0 disables it"
    )

    # API.
    api_url: str = "http://127.0.0.1:8000"
    api_key: SecretStr | None = None

    # Dashboard (/ui): signs the session cookie. Unset in development: a random secret per
    # process (sessions end on restart); unset elsewhere: sign-in is refused until it is set.
    session_secret: SecretStr | None = None
    session_ttl_s: int = Field(default=8 * 3600, ge=60, le=30 * 24 * 3600)

    # Encrypts secrets kept at rest (webhook signing secrets; services/core/secretbox.py). Required
    # in production (>= 32 characters); unset elsewhere: a fixed development key, not a secret.
    secrets_key: SecretStr | None = None

    @model_validator(mode="after")
    def _presign_key_is_a_pair(self):
        if bool(self.s3_presign_access_key) != bool(self.s3_presign_secret_key.get_secret_value()):
            raise ValueError(
                "set both DREAM_S3_PRESIGN_ACCESS_KEY and DREAM_S3_PRESIGN_SECRET_KEY, or neither"
            )
        return self

    @model_validator(mode="after")
    def _refuse_placeholders_outside_development(self):
        if self.env == "development":
            return self
        secret = self.s3_secret_key.get_secret_value().lower()
        if self.s3_endpoint and secret in _PLACEHOLDER_SECRETS:
            raise ValueError("DREAM_S3_SECRET_KEY is a placeholder; set a real secret")
        url = make_url(self.database_url)
        if (
            url.get_backend_name() != "sqlite"
            and (url.password or "").lower() in _PLACEHOLDER_SECRETS
        ):
            raise ValueError("DREAM_DATABASE_URL has a placeholder password; set a real one")
        session_secret = self.session_secret
        if session_secret is not None and (
            session_secret.get_secret_value().lower() in _PLACEHOLDER_SECRETS
            or len(session_secret.get_secret_value()) < 32
        ):
            raise ValueError(
                "DREAM_SESSION_SECRET is a placeholder or shorter than 32 characters; "
                "set a random one (python -c 'import secrets; print(secrets.token_urlsafe(32))')"
            )
        if self.env == "production":
            self._refuse_placeholder_credentials()
        return self

    def _refuse_placeholder_credentials(self) -> None:
        """Production only: every credential is real (the broker's password, the S3 access
        key, the secrets key, the LLM key when that translator is chosen), not just the secrets
        above."""
        broker = make_url(self.broker_url) if "://" in self.broker_url else None
        if (
            broker is not None
            and broker.drivername.startswith("redis")
            and (broker.password or "").lower() in _PLACEHOLDER_SECRETS
        ):
            raise ValueError("DREAM_BROKER_URL has no or a placeholder Redis password; set one")
        if self.s3_endpoint and self.s3_access_key.lower() in _PLACEHOLDER_SECRETS:
            raise ValueError("DREAM_S3_ACCESS_KEY is a placeholder; set a real access key")
        secrets_key = self.secrets_key.get_secret_value() if self.secrets_key else ""
        if secrets_key.lower() in _PLACEHOLDER_SECRETS or len(secrets_key) < 32:
            raise ValueError(
                "DREAM_SECRETS_KEY is unset, a placeholder or shorter than 32 characters; set a "
                "random one (python -c 'import secrets; print(secrets.token_urlsafe(32))')"
            )
        if self.taskspec_translator == "llm" and (
            self.llm_api_key is None
            or self.llm_api_key.get_secret_value().lower() in _PLACEHOLDER_SECRETS
        ):
            raise ValueError(
                "DREAM_LLM_API_KEY is unset or a placeholder while DREAM_TASKSPEC_TRANSLATOR=llm"
            )


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
