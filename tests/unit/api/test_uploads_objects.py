"""Unit tests of the object parts of a job upload (services/api/uploads.py): `object_mesh.<name>`
and `object_video.<name>` stream to files of their own, hashed and sniffed, their bytes counted
with the video's against one limit, and a bad or repeated part is refused naming it."""

from __future__ import annotations

import hashlib

import pytest
import trimesh

from services.api.uploads import UploadTooLarge
from services.core.errors import InvalidInput, NotAVideoError
from tests.unit.api.test_uploads import (
    MB,
    Body,
    field_part,
    file_part,
    make_body,
    parse,
)


def job_with(video: bytes, *parts: bytes) -> bytes:
    return make_body(
        file_part("video", video, "capture.mp4", "video/mp4"),
        field_part("manifest", b"{}"),
        *parts,
    )


@pytest.fixture
def glb_bytes(tmp_path) -> bytes:
    path = tmp_path / "box.glb"
    trimesh.creation.box().export(path)
    return path.read_bytes()


def test_object_parts_stream_to_their_own_hashed_sniffed_files(video_bytes, glb_bytes, tmp_dir):
    data = job_with(
        video_bytes,
        file_part("object_mesh.crate", glb_bytes, "crate.glb", "model/gltf-binary"),
        file_part("object_video.peach", video_bytes, "peach.mp4", "video/mp4"),
    )
    upload = parse(Body(data, 1000), tmp_dir)
    mesh, video = upload.objects["object_mesh.crate"], upload.objects["object_video.peach"]
    assert (mesh.kind, mesh.name, mesh.format) == ("mesh", "crate", "glb")
    assert mesh.filename == "crate.glb"
    assert mesh.path.read_bytes() == glb_bytes and mesh.size == len(glb_bytes)
    assert mesh.sha256 == hashlib.sha256(glb_bytes).hexdigest()
    assert (video.kind, video.name) == ("video", "peach") and video.format
    assert video.path.read_bytes() == video_bytes
    upload.discard()
    assert list(tmp_dir.iterdir()) == []


def test_object_parts_count_against_the_upload_limit(video_bytes, glb_bytes, tmp_dir):
    data = job_with(video_bytes, file_part("object_mesh.a", glb_bytes * 50, "a.glb", "x/y"))
    limit = len(video_bytes) + len(glb_bytes) * 10  # the video alone fits, not with the mesh
    with pytest.raises(UploadTooLarge, match="video and object parts"):
        parse(Body(data), tmp_dir, max_video=limit)
    assert list(tmp_dir.iterdir()) == []


@pytest.mark.parametrize(
    ("part", "data", "error", "message"),
    [
        ("object_mesh.crate", b"\x89PNG\r\n\x1a\n" + bytes(100), InvalidInput, "is not a mesh"),
        ("object_video.crate", b"ply\nformat ascii 1.0\n", NotAVideoError, "is not a video"),
        ("object_mesh.bad/name", b"ply\n", InvalidInput, "unknown form part"),
        ("object_thing.crate", b"ply\n", InvalidInput, "unknown form part"),
    ],
)
def test_bad_object_parts_are_refused_naming_them(video_bytes, tmp_dir, part, data, error, message):
    body = job_with(video_bytes, file_part(part, data, "f.bin", "x/y"))
    with pytest.raises(error, match=message) as info:
        parse(Body(body), tmp_dir)
    assert info.value.errors[0]["path"] == f"body.{part}"
    assert list(tmp_dir.iterdir()) == []


def test_a_repeated_object_part_is_refused(video_bytes, glb_bytes, tmp_dir):
    part = file_part("object_mesh.a", glb_bytes, "a.glb", "x/y")
    with pytest.raises(InvalidInput, match=r"more than one 'object_mesh\.a'"):
        parse(Body(job_with(video_bytes, part, part)), tmp_dir, max_video=64 * MB)
