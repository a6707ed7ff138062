"""`dream admin` (tenants, API keys) and `dream db` (migrations)."""

from __future__ import annotations

import typer

from services.cli.app import admin, db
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
