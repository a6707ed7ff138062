"""Dependencies of the routes, as Annotated aliases: settings, runtime, session, tenant."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, status

from services.settings import Settings
from services.store import repo
from services.store.db import session_scope
from services.store.models import Tenant
from services.workers.runner import Runtime


def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def get_app_settings(rt: RuntimeDep) -> Settings:
    return rt.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]


def get_tenant(request: Request, settings: SettingsDep) -> Tenant:
    """The caller's tenant from `Authorization: Bearer KEY`, looked up in a short session (an
    upload can take minutes; it must not hold a database connection meanwhile)."""
    header = request.headers.get("authorization", "")
    scheme, _, key = header.partition(" ")
    if scheme.lower() != "bearer" or not key.strip():
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing API key (Authorization: Bearer KEY)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    tenant = tenant_for_key_hash(repo.hash_api_key(key.strip()), settings)
    if tenant is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED, "invalid API key", headers={"WWW-Authenticate": "Bearer"}
        )
    return tenant


def tenant_for_key_hash(key_hash: str, settings: Settings) -> Tenant | None:
    """The tenant of the unrevoked key with this hash, read in a short session of its own."""
    with session_scope(settings.database_url) as session:
        return repo.tenant_for_key_hash(session, key_hash=key_hash)


TenantDep = Annotated[Tenant, Depends(get_tenant)]
