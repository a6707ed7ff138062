"""`dream submit --batch` object files (issue 21), without a server: a .jsonl line's "objects"
and a capture directory's object_mesh.<name>.<ext> / object_video.<name>.<ext> files become
the line's object parts, sent by upload id; the idempotency key covers their bytes and stays
what it was for lines without objects; bad "objects" name the line."""

from __future__ import annotations

import json

import pytest
import typer

from services.cli.jobs import LocalJob, batch_line, local_batch_jobs


def _files(tmp_path):
    for name in ("capture.mp4", "cube.glb", "orbit.mp4"):
        (tmp_path / name).write_bytes(name.encode())
    (tmp_path / "manifest.json").write_text(json.dumps({"version": "1"}))


def test_jsonl_lines_name_object_files_relative_to_the_file(tmp_path):
    _files(tmp_path)
    objects = {"object_mesh.cube": "cube.glb", "object_video.banana": "orbit.mp4"}
    line = {"video": "capture.mp4", "manifest": "manifest.json", "objects": objects}
    (tmp_path / "b.jsonl").write_text(json.dumps(line) + "\n")
    [job] = local_batch_jobs(tmp_path / "b.jsonl")
    assert job.objects == {
        "object_mesh.cube": tmp_path / "cube.glb",
        "object_video.banana": tmp_path / "orbit.mp4",
    }


@pytest.mark.parametrize(
    ("objects", "message"),
    [
        ({"object_mesh.cube": "missing.glb"}, "object_mesh.cube"),
        ({"mesh.cube": "cube.glb"}, "object_mesh.<name>"),
        (["cube.glb"], "object_mesh.<name>"),
    ],
)
def test_bad_objects_name_the_line(tmp_path, objects, message):
    _files(tmp_path)
    line = {"video": "capture.mp4", "manifest": "manifest.json", "objects": objects}
    (tmp_path / "b.jsonl").write_text("\n" + json.dumps(line) + "\n")
    with pytest.raises(typer.BadParameter) as caught:
        local_batch_jobs(tmp_path / "b.jsonl")
    assert "b.jsonl:2" in str(caught.value) and message in str(caught.value)


def test_a_capture_directory_picks_up_object_files_by_part_name(tmp_path):
    d = tmp_path / "captures" / "one"
    d.mkdir(parents=True)
    _files(d)
    (d / "cube.glb").rename(d / "object_mesh.cube.glb")
    (d / "orbit.mp4").rename(d / "object_video.banana.mp4")
    [job] = local_batch_jobs(tmp_path / "captures")
    assert job.objects == {
        "object_mesh.cube": d / "object_mesh.cube.glb",
        "object_video.banana": d / "object_video.banana.mp4",
    }


def test_lines_send_object_upload_ids_and_key_on_their_bytes(tmp_path):
    video, mesh = tmp_path / "v.mp4", tmp_path / "m.glb"
    uploads = {
        video: {"upload_id": "u-video", "sha256": "a" * 64},
        mesh: {"upload_id": "u-mesh", "sha256": "b" * 64},
    }
    bare = LocalJob("l", video, {"version": "1"})
    with_mesh = LocalJob("l", video, {"version": "1"}, objects={"object_mesh.cube": mesh})
    line = batch_line(with_mesh, uploads)
    assert line["objects"] == {"object_mesh.cube": "u-mesh"} and line["upload"] == "u-video"
    assert "objects" not in batch_line(bare, uploads)
    assert line["idempotency_key"] != batch_line(bare, uploads)["idempotency_key"]
    other = {**uploads, mesh: {"upload_id": "u-mesh2", "sha256": "c" * 64}}
    assert batch_line(with_mesh, other)["idempotency_key"] != line["idempotency_key"]
