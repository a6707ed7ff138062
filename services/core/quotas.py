"""Per-tenant limits on what one job may ask for and what a tenant may have in flight, and the
checks a submission passes before anything is stored. Pure: the store reads usage, this decides."""

from __future__ import annotations

from dataclasses import dataclass, fields

from services.core.errors import InvalidInput


class LimitExceeded(InvalidInput):
    """A submission over a tenant limit. Per-job limits are 422 (the same request will never
    pass); rate and concurrency limits are 429 with Retry-After (it may pass later)."""

    def __init__(self, *, limit: str, value: float, maximum: float, retry_after_s: int | None):
        unit = " machine-seconds" if limit == "machine_s_per_day" else ""
        message = f"{limit} limit exceeded: {_number(value)}{unit} > {_number(maximum)}"
        super().__init__(message, errors=[{"path": f"limits.{limit}", "message": message}])
        self.limit, self.value, self.maximum = limit, value, maximum
        self.retry_after_s = retry_after_s
        self.status_code = 422 if retry_after_s is None else 429


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:.1f}"


@dataclass(frozen=True)
class TenantLimits:
    """What one tenant may use. A per-tenant override of any field lives in the database; the
    rest come from settings (DREAM_TENANT_MAX_...)."""

    demos_per_job: int
    shards_per_job: int
    running_jobs: int  # jobs not yet terminal (queued or running)
    queued_shards: int  # stage rows not yet started (pending or queued), all jobs together
    machine_s_per_day: float  # measured machine time of the last 24 hours

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def defaults_from(cls, settings: object) -> TenantLimits:
        """Every tenant's limits unless overridden: settings.tenant_max_<name>."""
        return cls(**{name: getattr(settings, f"tenant_max_{name}") for name in cls.names()})


@dataclass(frozen=True)
class TenantUsage:
    running_jobs: int
    queued_shards: int
    machine_s_last_day: float


RETRY_AFTER_CONCURRENCY_S = 60
RETRY_AFTER_DAILY_S = 3600


def check_job_size(limits: TenantLimits, *, demos: int, shards: int) -> None:
    """Raises LimitExceeded (422) when one job asks for more demos or stage shards than the
    tenant may have in one job."""
    if demos > limits.demos_per_job:
        raise LimitExceeded(
            limit="demos_per_job", value=demos, maximum=limits.demos_per_job, retry_after_s=None
        )
    if shards > limits.shards_per_job:
        raise LimitExceeded(
            limit="shards_per_job", value=shards, maximum=limits.shards_per_job, retry_after_s=None
        )


def check_tenant_usage(limits: TenantLimits, usage: TenantUsage, *, new_shards: int) -> None:
    """Raises LimitExceeded (429) when accepting one more job of `new_shards` stage shards
    would take the tenant over a concurrency limit, or its daily machine time is spent."""
    if usage.running_jobs + 1 > limits.running_jobs:
        raise LimitExceeded(
            limit="running_jobs",
            value=usage.running_jobs + 1,
            maximum=limits.running_jobs,
            retry_after_s=RETRY_AFTER_CONCURRENCY_S,
        )
    if usage.queued_shards + new_shards > limits.queued_shards:
        raise LimitExceeded(
            limit="queued_shards",
            value=usage.queued_shards + new_shards,
            maximum=limits.queued_shards,
            retry_after_s=RETRY_AFTER_CONCURRENCY_S,
        )
    if usage.machine_s_last_day >= limits.machine_s_per_day:
        raise LimitExceeded(
            limit="machine_s_per_day",
            value=round(usage.machine_s_last_day, 1),
            maximum=limits.machine_s_per_day,
            retry_after_s=RETRY_AFTER_DAILY_S,
        )
