"""Unit tests of the object asset library (services/assets): every built-in asset
builds with its metric size and convex collision pieces that keep containers open, the
procedural shapes look like what they are, the disk cache, user meshes, unknown names."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from services.assets import (
    asset_spec,
    color_from_name,
    get_asset,
    list_assets,
    register_asset_from_mesh,
)
from services.assets.convex import obj_object_vertices
from services.core.errors import InvalidInput

REQUIRED = ("block", "bowl", "plate", "banana", "peach", "mug", "cup")


def inside_any_hull(hulls, points: np.ndarray) -> np.ndarray:
    inside = np.zeros(len(points), dtype=bool)
    for hull in hulls:
        eq = ConvexHull(hull).equations
        inside |= np.all(points @ eq[:, :3].T + eq[:, 3] <= 1e-9, axis=1)
    return inside


def cavity_points(
    radius: float, z_lo: float, z_hi: float, *, x0: float = 0.0, n: int = 2000
) -> np.ndarray:
    """Points filling a vertical cylinder around (x0, 0) in the asset frame."""
    rng = np.random.default_rng(0)
    r = np.sqrt(rng.uniform(0, 1, n)) * radius
    theta = rng.uniform(0, 2 * np.pi, n)
    return np.c_[x0 + r * np.cos(theta), r * np.sin(theta), rng.uniform(z_lo, z_hi, n)]


def test_library_has_the_required_assets():
    assert set(REQUIRED) <= set(list_assets())
    assert {"red_bowl", "yellow_bowl", "black_bowl"} <= set(list_assets())


@pytest.mark.parametrize("name", sorted(set(list_assets())))
def test_builtin_asset_builds_with_its_declared_size(name):
    asset = get_asset(name)
    spec = asset_spec(name)
    assert asset.visual_mesh.is_file()
    assert asset.collision_meshes and all(p.is_file() for p in asset.collision_meshes)
    np.testing.assert_allclose(asset.native_size_m, spec.native_size_m, atol=1e-3)
    # Collision pieces hug the visual bounding box (centred on the origin) to within 3 mm.
    points = np.vstack(asset.collision_hulls)
    half = np.asarray(asset.native_size_m) / 2
    assert np.all(np.abs(points) <= half + 0.003)
    assert np.all(points.max(axis=0) >= half - 0.006) and np.all(points.min(axis=0) <= 0.006 - half)
    assert asset.category in ("block", "fruit", "container", "plate")
    assert asset.default_color is not None


@pytest.mark.parametrize(
    "name, radius, z_lo, z_hi, x0",
    [
        ("bowl", 0.045, -0.015, 0.03, 0.0),  # scan, 71 mm tall: floor at about -0.027
        ("yellow_bowl", 0.045, -0.015, 0.03, 0.0),
        # 95 mm tall, floor 8 mm thick; the handle moves the box centre 13 mm off the axis.
        ("mug", 0.03, -0.03, 0.045, -0.0131),
        ("cup", 0.022, -0.03, 0.048, 0.0),
        ("plate", 0.08, 0.0, 0.016, 0.0),  # 33 mm tall; the well is above the centre
    ],
)
def test_containers_keep_their_cavity(name, radius, z_lo, z_hi, x0):
    hulls = get_asset(name).collision_hulls
    filled = inside_any_hull(hulls, cavity_points(radius, z_lo, z_hi, x0=x0)).mean()
    assert filled < 0.03


def test_solid_assets_are_solid():
    for name in ("block", "peach", "banana"):
        hulls = get_asset(name).collision_hulls
        assert inside_any_hull(hulls, np.zeros((1, 3)))[0] or name == "banana"
    # The banana is curved: its pieces are tighter than one hull around all of it.
    hulls = get_asset("banana").collision_hulls
    pieces = sum(ConvexHull(h).volume for h in hulls)
    assert pieces < 0.95 * ConvexHull(np.vstack(hulls)).volume


def test_procedural_shapes():
    import trimesh

    banana = trimesh.load(get_asset("banana").visual_mesh, force="mesh")
    # Tapered: cross-sections near the tips are much thinner than in the middle.
    x = banana.vertices[:, 0]
    span = x.max() - x.min()
    middle = banana.vertices[np.abs(x) < 0.05 * span]
    tip = banana.vertices[x > x.max() - 0.05 * span]
    assert np.ptp(tip[:, 2]) < 0.5 * np.ptp(middle[:, 2])
    assert len(get_asset("banana").collision_meshes) >= 2  # curved: not one hull
    # Colours: yellow body.
    colors = np.asarray(banana.visual.vertex_colors)[:, :3].astype(int)
    assert np.median(colors[:, 0]) > 200 and np.median(colors[:, 2]) < 100

    peach = get_asset("peach").native_size_m
    assert peach[2] < 0.95 * peach[0]  # squashed

    mug = get_asset("mug")
    assert mug.native_size_m[0] > mug.native_size_m[1] + 0.02  # the handle sticks out

    cup = trimesh.load(get_asset("cup").visual_mesh, force="mesh")
    v = cup.vertices
    radius = np.hypot(v[:, 0], v[:, 1])
    top = radius[v[:, 2] > v[:, 2].max() - 1e-4].max()
    bottom = radius[v[:, 2] < v[:, 2].min() + 1e-4].max()
    assert top > bottom + 0.008  # tapered


def test_scans_keep_their_attribution():
    for name in ("plate", "bowl", "yellow_bowl", "black_bowl"):
        asset = get_asset(name)
        assert "Google Scanned Objects" in asset.source and "CC-BY-4.0" in asset.source
        assert asset.texture_color is not None
    mtl = get_asset("plate").visual_mesh.with_name("model.mtl").read_text()
    assert "Creative Commons Attribution 4.0" in mtl


def test_cache_is_reused_and_honours_dream_cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("DREAM_CACHE_DIR", str(tmp_path))
    first = get_asset("peach")
    assert first.visual_mesh.is_relative_to(tmp_path / "assets")
    assert first.visual_mesh.parent.name.startswith("peach-")
    stamp = first.visual_mesh.stat().st_mtime_ns
    meta = json.loads((first.visual_mesh.parent / "asset.json").read_text())
    assert meta["collision_meshes"] == [p.name for p in first.collision_meshes]
    # A fresh process would load, not rebuild: simulate by clearing the in-memory memo.
    from services.assets import library

    library._BUILT.clear()
    again = get_asset("peach")
    assert again.visual_mesh == first.visual_mesh
    assert again.visual_mesh.stat().st_mtime_ns == stamp


def test_register_asset_from_mesh_scales_to_the_metric_size(tmp_path, monkeypatch):
    import trimesh

    monkeypatch.setenv("DREAM_CACHE_DIR", str(tmp_path / "cache"))
    path = tmp_path / "box_mm.stl"
    trimesh.creation.box(extents=(120.0, 60.0, 30.0)).export(path)  # millimetres
    asset = register_asset_from_mesh("test_tray", path, (0.12, 0.06, 0.03), "container")
    assert "test_tray" in list_assets()
    np.testing.assert_allclose(asset.native_size_m, (0.12, 0.06, 0.03), atol=1e-6)
    assert asset.category == "container"
    np.testing.assert_allclose(asset.scale_for((0.24, 0.06, 0.015)), (2.0, 1.0, 0.5))
    assert asset.mass_for((0.24, 0.06, 0.03)) == pytest.approx(2 * asset.mass_kg)
    (hull,) = asset.collision_hulls  # a box is one convex piece
    np.testing.assert_allclose(np.ptp(hull, axis=0), (0.12, 0.06, 0.03), atol=1e-6)


def test_register_asset_from_mesh_refuses_bad_input(tmp_path):
    with pytest.raises(InvalidInput) as exc:
        register_asset_from_mesh("block", tmp_path / "missing.obj", (0.1, 0.0, 0.1))
    paths = [e["path"] for e in exc.value.errors]
    assert paths == ["name", "mesh_path", "size_m"]


def test_unknown_asset_names_the_field_and_the_known_assets():
    with pytest.raises(InvalidInput) as exc:
        get_asset("teapot", path="objects[2].asset")
    (error,) = exc.value.errors
    assert error["path"] == "objects[2].asset"
    assert error["message"].startswith("unknown asset 'teapot'; known: ")
    assert "banana" in error["message"] and "plate" in error["message"]


def test_mesh_file_paths_are_assets(tmp_path):
    import trimesh

    path = tmp_path / "wedge.obj"
    trimesh.creation.box(extents=(0.05, 0.02, 0.02)).export(path)
    asset = get_asset(str(path))
    np.testing.assert_allclose(asset.native_size_m, (0.05, 0.02, 0.02), atol=1e-6)
    with pytest.raises(InvalidInput, match="does not exist"):
        get_asset(str(tmp_path / "nothing.obj"))


def test_colour_words():
    assert color_from_name("blue_block") == "blue"
    assert color_from_name("big-red-mug2") == "red"
    assert color_from_name("banana") is None


def test_collision_pieces_are_convex():
    for path in get_asset("mug").collision_meshes:
        (vertices,) = obj_object_vertices(path)
        hull = ConvexHull(vertices)
        assert len(hull.vertices) == len(np.unique(vertices.round(9), axis=0))
