"""Unit tests of uploaded object meshes (services/assets/uploaded.py): the format from the bytes,
limits read from headers before loading, references to other files refused, unreadable and
flat meshes refused naming the part, and a textured GLB turned from glTF's +Y up to +Z up,
built into an asset scaled to its size with convex pieces (cached by content) whose splat
carries the texture's colours."""

from __future__ import annotations

import base64
import json
import struct

import numpy as np
import pytest
import trimesh
from PIL import Image

from services.assets import get_asset
from services.assets.uploaded import (
    MeshLimits,
    build_uploaded_asset,
    check_uploaded_mesh,
    count_mesh,
    oriented_mesh_path,
    sniff_mesh,
    upload_asset_name,
)
from services.core.errors import InvalidInput


def make_textured_glb(path, *, extents=(2.0, 1.0, 1.0), seed: int = 0):
    """A box whose texture is red on its left half (u < 0.5) and blue on its right, every
    vertex's u from its x (so the -x half of the box is red): a GLB with the PNG embedded."""
    box = trimesh.creation.box(extents=extents).subdivide().subdivide()
    rng = np.random.default_rng(seed)
    u = (box.vertices[:, 0] - box.vertices[:, 0].min()) / np.ptp(box.vertices[:, 0])
    uv = np.stack([0.05 + 0.9 * u, rng.uniform(0.1, 0.9, len(u))], axis=1)
    texture = np.zeros((32, 32, 3), dtype=np.uint8)
    texture[:, :16] = (230, 20, 20)
    texture[:, 16:] = (20, 20, 230)
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture))
    box.export(path)
    return path


def test_formats_are_sniffed_from_the_bytes(tmp_path):
    box = trimesh.creation.box()
    for fmt in ("glb", "ply", "obj", "stl"):
        path = tmp_path / f"box.{fmt}"
        box.export(path)
        head = path.read_bytes()[:4096]
        assert sniff_mesh(head, "upload") == (fmt if fmt != "stl" else None)
        assert sniff_mesh(head, "part.stl") == fmt
    assert sniff_mesh(b'{"asset": {"version": "2.0"}}') == "gltf"
    assert sniff_mesh(b"\x89PNG\r\n\x1a\n....") is None
    assert sniff_mesh(b"hello world\nthis is text\n") is None
    assert upload_asset_name("upload:my_mug") == "my_mug"
    assert upload_asset_name("mug") is None and upload_asset_name("upload:../x") is None


def test_limits_are_read_from_headers_before_loading(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3)  # 1280 faces, 642 vertices
    for fmt in ("glb", "ply", "obj", "stl"):
        path = tmp_path / f"sphere.{fmt}"
        sphere.export(path)
        counts = count_mesh(path, fmt, part="object_mesh.s")
        assert counts.triangles == 1280
        with pytest.raises(InvalidInput) as info:
            count_mesh(path, fmt, part="object_mesh.s", limits=MeshLimits(max_triangles=1000))
        [error] = info.value.errors
        assert error["path"] == "body.object_mesh.s"
        assert error["limit"] == "DREAM_MAX_MESH_TRIANGLES" and error["value"] == 1280
    with pytest.raises(InvalidInput, match="DREAM_MAX_MESH_BYTES"):
        count_mesh(path, "stl", part="object_mesh.s", limits=MeshLimits(max_bytes=1000))
    # A binary STL declaring ten million triangles in 84 bytes is refused from its header.
    bomb = tmp_path / "bomb.stl"
    bomb.write_bytes(b"\0" * 80 + struct.pack("<I", 10_000_000))
    with pytest.raises(InvalidInput, match="does not hold its declared triangles"):
        count_mesh(bomb, "stl", part="object_mesh.b")
    glb = make_textured_glb(tmp_path / "tex.glb")
    assert count_mesh(glb, "glb", part="p").texture_pixels == 32 * 32
    with pytest.raises(InvalidInput, match="DREAM_MAX_MESH_TEXTURE_PIXELS"):
        count_mesh(glb, "glb", part="p", limits=MeshLimits(max_texture_pixels=1000))


def test_references_to_other_files_are_refused(tmp_path):
    obj = tmp_path / "part.obj"
    obj.write_text("mtllib ../../etc/secret.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(InvalidInput, match="outside itself"):
        count_mesh(obj, "obj", part="object_mesh.p")
    gltf = tmp_path / "part.gltf"
    doc = {"asset": {"version": "2.0"}, "buffers": [{"uri": "/etc/passwd", "byteLength": 9}]}
    gltf.write_text(json.dumps(doc))
    with pytest.raises(InvalidInput, match="outside itself"):
        count_mesh(gltf, "gltf", part="object_mesh.p")
    png = base64.b64encode(b"not an image").decode()
    doc = {"asset": {"version": "2.0"}, "images": [{"uri": f"data:image/png;base64,{png}"}]}
    gltf.write_text(json.dumps(doc))
    with pytest.raises(InvalidInput, match="unreadable image header"):
        count_mesh(gltf, "gltf", part="object_mesh.p")


def test_unreadable_and_flat_meshes_are_refused_naming_the_part(tmp_path):
    junk = tmp_path / "junk.glb"
    junk.write_bytes(b"glTF" + b"\xff" * 200)
    with pytest.raises(InvalidInput) as info:
        check_uploaded_mesh(junk, part="object_mesh.junk")
    assert info.value.errors[0]["path"] == "body.object_mesh.junk"
    assert "unreadable glb" in info.value.message
    plane = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2]])
    flat = tmp_path / "flat.ply"
    plane.export(flat)
    with pytest.raises(InvalidInput, match="zero volume") as info:
        check_uploaded_mesh(flat, part="object_mesh.flat")
    assert info.value.errors[0]["path"] == "body.object_mesh.flat"
    text = tmp_path / "notes.txt"
    text.write_text("a shopping list\n")
    with pytest.raises(InvalidInput, match="is not a mesh"):
        check_uploaded_mesh(text, part="object_mesh.notes")


def test_a_textured_glb_becomes_a_scaled_asset_with_its_texture_in_the_splat(tmp_path, monkeypatch):
    monkeypatch.setenv("DREAM_CACHE_DIR", str(tmp_path / "cache"))
    glb = make_textured_glb(tmp_path / "crate.glb", extents=(2.0, 1.0, 0.5))
    counts, check = check_uploaded_mesh(glb, part="object_mesh.crate", filename="crate.glb")
    assert counts.texture_pixels == 32 * 32 and check.textured and check.watertight
    assert check.volume == pytest.approx(1.0)
    # glTF is +Y up: the file's y (1.0) becomes the height, its z (0.5) the depth.
    upright = oriented_mesh_path(glb, "glb")
    assert np.allclose(trimesh.load(upright, force="mesh").extents, (2.0, 0.5, 1.0), atol=1e-6)
    size = (0.12, 0.05, 0.04)
    build_uploaded_asset("upload:crate", glb, "glb", size)
    built = sorted(p.name for p in (tmp_path / "cache" / "assets").iterdir())
    build_uploaded_asset("upload:crate", glb, "glb", size)  # same bytes: the cache answers
    assert sorted(p.name for p in (tmp_path / "cache" / "assets").iterdir()) == built

    from services.assets.library import register_asset_from_mesh
    from services.core.manifest import Pose
    from services.core.scene import SceneObject
    from services.renderer.compose import object_gaussians
    from services.renderer.gaussians import SH_C0

    asset = register_asset_from_mesh("upload:crate", upright, size)
    assert asset is get_asset("upload:crate")
    assert np.allclose(asset.native_size_m, size, atol=1e-6)
    assert asset.collision_meshes and all(p.is_file() for p in asset.collision_meshes)
    obj = SceneObject(
        name="crate",
        asset="upload:crate",
        category="object",
        color=None,
        size_m=size,
        initial_pose=Pose(position=(0.0, 0.0, 0.0)),
        movable=True,
        mass_kg=0.1,
    )
    g = object_gaussians(obj, spacing_m=0.004)
    rgb = (g.sh[:, 0] * SH_C0 + 0.5).numpy()
    x = g.means[:, 0].numpy()
    left, right = rgb[x < -0.02].mean(axis=0), rgb[x > 0.02].mean(axis=0)
    assert left[0] > 0.6 and left[2] < 0.3, left  # the red half of the texture
    assert right[2] > 0.6 and right[0] < 0.3, right  # the blue half
    # An object whose name says a colour ("green_crate") still shows the user's texture.
    named = obj.model_copy(update={"name": "green_crate", "color": "green"})
    rgb_named = (object_gaussians(named, spacing_m=0.004).sh[:, 0] * SH_C0 + 0.5).numpy()
    assert np.allclose(rgb_named, rgb)
