"""Object assets: built-in procedural meshes (block, banana, peach, mug, cup) and real scans
(plate and bowls, Google Scanned Objects, CC-BY-4.0), user meshes registered with a metric
size, each with a recentred visual mesh and cached convex collision pieces."""

from services.assets.colors import COLOR_RGBA, color_from_name, rgba
from services.assets.library import (
    Asset,
    AssetSpec,
    asset_spec,
    cache_root,
    get_asset,
    list_assets,
    register_asset_from_mesh,
)
from services.assets.scanned import AssetUnavailable

__all__ = [
    "COLOR_RGBA",
    "Asset",
    "AssetSpec",
    "AssetUnavailable",
    "asset_spec",
    "cache_root",
    "color_from_name",
    "get_asset",
    "list_assets",
    "register_asset_from_mesh",
    "rgba",
]
