"""`dream admin` (tenants, API keys, tenant limits) and `dream db` (migrations)."""

from __future__ import annotations

import typer

from services.cli.app import admin, db
from services.core.quotas import TenantLimits
from services.settings import get_settings
from services.store import repo
from services.store.db import session_scope
from services.store.migrate import upgrade_database


@db.command("upgrade")
def db_upgrade(revision: str = "head") -> None:
    """Apply migrations to DREAM_DATABASE_URL."""
    upgrade_database(get_settings().database_url, revision)
    typer.echo("database is at " + revision, err=True)


@admin.command("create-tenant")
def create_tenant(name: str) -> None:
    """Create a tenant; prints its id."""
    with session_scope(get_settings().database_url) as s:
        if repo.get_tenant_by_name(s, name=name):
            raise typer.BadParameter(f"tenant {name!r} exists")
        typer.echo(repo.create_tenant(s, name=name).id)


@admin.command("create-key")
def create_key(tenant: str, label: str = "") -> None:
    """Create an API key for a tenant (by name); prints the key once, it is stored hashed."""
    with session_scope(get_settings().database_url) as s:
        record = repo.get_tenant_by_name(s, name=tenant)
        if record is None:
            raise typer.BadParameter(f"no tenant {tenant!r}")
        _, key = repo.create_api_key(s, tenant_id=record.id, label=label)
    typer.echo(key)


@admin.command("revoke-key")
def revoke_key(key: str) -> None:
    """Revoke an API key by its id, its prefix (the first 12 characters, `dream_...`) or the
    key itself; the API refuses it from the next request on."""
    with session_scope(get_settings().database_url) as s:
        matches = repo.api_keys_matching(s, id_or_prefix=key.strip())
        if not matches:
            raise typer.BadParameter(f"no API key with id or prefix {key!r}")
        if len(matches) > 1:
            ids = ", ".join(m.id for m in matches)
            raise typer.BadParameter(f"{key!r} matches {len(matches)} keys ({ids}): pass the id")
        record = matches[0]
        state = "was already revoked" if record.revoked_at is not None else "revoked"
        repo.revoke_api_key(s, key_id=record.id)
        typer.echo(f"key {record.id} ({record.prefix}..., tenant {record.tenant_id}) {state}")


@admin.command("set-limits")
def set_limits(
    tenant: str,
    demos_per_job: int | None = typer.Option(None, min=1, help="target_demos of one job"),
    shards_per_job: int | None = typer.Option(None, min=1, help="stage shards of one job"),
    running_jobs: int | None = typer.Option(None, min=1, help="jobs queued or running at once"),
    queued_shards: int | None = typer.Option(None, min=1, help="shards not started, all jobs"),
    machine_s_per_day: float | None = typer.Option(
        None, min=1, help="machine-seconds measured in the last 24 hours"
    ),
) -> None:
    """Override some of a tenant's limits (the rest keep their DREAM_TENANT_MAX_* default);
    prints the limits now in force."""
    with session_scope(get_settings().database_url) as s:
        record = repo.get_tenant_by_name(s, name=tenant)
        if record is None:
            raise typer.BadParameter(f"no tenant {tenant!r}")
        repo.set_tenant_limits(
            s,
            tenant_id=record.id,
            demos_per_job=demos_per_job,
            shards_per_job=shards_per_job,
            running_jobs=running_jobs,
            queued_shards=queued_shards,
            machine_s_per_day=machine_s_per_day,
        )
        _echo_limits(s, record.id)


@admin.command("show-limits")
def show_limits(tenant: str) -> None:
    """Print a tenant's limits in force (its overrides over the defaults), one per line."""
    with session_scope(get_settings().database_url) as s:
        record = repo.get_tenant_by_name(s, name=tenant)
        if record is None:
            raise typer.BadParameter(f"no tenant {tenant!r}")
        _echo_limits(s, record.id)


def _echo_limits(session, tenant_id: str) -> None:
    limits = repo.tenant_limits(
        session, tenant_id=tenant_id, defaults=TenantLimits.defaults_from(get_settings())
    )
    for name in limits.names():
        typer.echo(f"{name}\t{getattr(limits, name)}")
