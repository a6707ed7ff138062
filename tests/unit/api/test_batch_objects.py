"""Object uploads in batches without servers: a mesh body spools as kind "mesh" (its own size
limit), a line's `objects` field names only object_mesh.<name> / object_video.<name> parts, and a
line's objects must match its manifest's "upload:<name>" assets (routers/batches.py)."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Iterable

import pytest
import trimesh

from services.api.routers.batches import RawLine, _check_line_objects, parse_batch_line
from services.api.routers.uploads import spool_upload
from services.api.uploads import UploadTooLarge
from services.core.errors import InvalidInput
from tests.factories.manifest import make_manifest


async def _chunks(parts: Iterable[bytes]) -> AsyncIterator[bytes]:
    for part in parts:
        yield part


def spool(data: bytes, tmp_path, *, filename: str = "", max_mesh_bytes: int | None = None):
    return asyncio.run(
        spool_upload(
            _chunks([data[:700], data[700:]]),
            max_video_bytes=10**7,
            tmp_dir=tmp_path,
            max_mesh_bytes=max_mesh_bytes,
            filename=filename,
        )
    )


def _line(objects: dict | None = None, asset: str = "upload:cube") -> RawLine:
    manifest = make_manifest()
    manifest["objects"][0]["asset"] = asset
    line = {"upload": "u1", "manifest": manifest}
    if objects is not None:
        line["objects"] = objects
    return RawLine(1, json.dumps(line).encode())


def test_a_mesh_body_spools_as_a_mesh_with_its_own_limit(tmp_path):
    box = trimesh.creation.box(extents=(0.04, 0.04, 0.04))
    glb = box.export(file_type="glb")
    stl = box.export(file_type="stl")  # binary STL: no magic, known by the file name
    assert (spool(glb, tmp_path).kind, spool(glb, tmp_path).format) == ("mesh", "glb")
    assert spool(stl, tmp_path, filename="box.stl").format == "stl"
    with pytest.raises(UploadTooLarge):
        spool(glb, tmp_path, max_mesh_bytes=len(glb) - 1)
    assert spool(glb, tmp_path, max_mesh_bytes=len(glb)).size == len(glb)


def test_a_lines_objects_field_takes_only_object_parts():
    parsed = parse_batch_line(_line({"object_mesh.cube": "m1"}))
    assert parsed.line.objects == {"object_mesh.cube": "m1"}
    for bad in ({"mesh.cube": "m1"}, {"object_mesh.a b": "m1"}, {"object_video.cube": ""}):
        with pytest.raises(InvalidInput) as caught:
            parse_batch_line(_line(bad))
        assert caught.value.errors[0]["path"] == "objects", caught.value.errors


@pytest.mark.parametrize(
    ("objects", "asset", "paths"),
    [
        (None, "upload:cube", {"manifest.objects.0.asset"}),
        ({"object_mesh.cube": "m", "object_video.cube": "v"}, "upload:cube",
         {"manifest.objects.0.asset"}),
        ({"object_mesh.mug": "m"}, "block", {"objects.object_mesh.mug"}),
        ({"object_mesh.mug": "m"}, "upload:cube",
         {"manifest.objects.0.asset", "objects.object_mesh.mug"}),
    ],
)  # fmt: skip
def test_a_lines_objects_must_match_its_manifest(objects, asset, paths):
    with pytest.raises(InvalidInput) as caught:
        _check_line_objects(parse_batch_line(_line(objects, asset)))
    assert {e["path"] for e in caught.value.errors} == paths, caught.value.errors
    _check_line_objects(parse_batch_line(_line({"object_video.cube": "v"})))  # matches
