"""/v1/schemas: the published JSON Schemas (workspace manifest, scene description)."""

from __future__ import annotations

from fastapi import APIRouter

from services.core.manifest import manifest_json_schema
from services.core.scene import scene_json_schema

router = APIRouter(prefix="/v1/schemas", tags=["schemas"])


@router.get("/manifest")
def get_manifest_schema() -> dict:
    return manifest_json_schema()


@router.get("/scene")
def get_scene_schema() -> dict:
    return scene_json_schema()
