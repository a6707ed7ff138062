"""/v1/schemas: the published JSON Schemas (the workspace manifest)."""

from __future__ import annotations

from fastapi import APIRouter

from services.core.manifest import manifest_json_schema

router = APIRouter(prefix="/v1/schemas", tags=["schemas"])


@router.get("/manifest")
def get_manifest_schema() -> dict:
    return manifest_json_schema()
