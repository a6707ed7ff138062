"""Unit tests of batch submissions without servers: JSON Lines reading and line validation
(routers/batches.py), raw-body spooling of uploads (routers/uploads.py), the idempotency
fingerprint (workers/submission.py), the repo functions on migrated SQLite, and the CLI's local
batch lines (cli/jobs.py)."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Iterable
from pathlib import Path

import pytest
import typer

from services.api.routers.batches import RawLine, parse_batch_line, read_jsonl_lines
from services.api.routers.uploads import spool_upload
from services.api.uploads import MAX_STILL_BYTES, UploadTooLarge
from services.cli.jobs import batch_line, local_batch_jobs
from services.core.errors import InvalidInput, NotAVideoError
from services.core.manifest import parse_manifest
from services.store import repo
from services.store.db import session_scope
from services.store.migrate import upgrade_database
from services.store.models import Job, StageRun
from services.workers.submission import request_fingerprint
from tests.factories.manifest import make_manifest

PNG = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(2000)


async def _chunks(parts: Iterable[bytes]) -> AsyncIterator[bytes]:
    for part in parts:
        yield part


def read_lines(parts: Iterable[bytes], max_lines: int = 10, max_bytes: int = 10**6):
    return asyncio.run(read_jsonl_lines(_chunks(parts), max_lines=max_lines, max_bytes=max_bytes))


def test_lines_keep_their_numbers_across_chunks_and_blank_lines():
    body = b'{"a": 1}\n\n{"b": 2}\r\n   \n{"c": 3}'
    for size in (1, 3, 7, len(body)):
        parts = [body[i : i + size] for i in range(0, len(body), size)]
        lines = read_lines(parts)
        assert [(raw.number, raw.text) for raw in lines] == [
            (1, b'{"a": 1}'),
            (3, b'{"b": 2}'),
            (5, b'{"c": 3}'),
        ]


def test_more_lines_than_the_limit_or_a_bigger_body_is_413():
    body = b"{}\n" * 4
    assert len(read_lines([body], max_lines=4)) == 4
    with pytest.raises(UploadTooLarge, match="more than 3 lines"):
        read_lines([body], max_lines=3)
    with pytest.raises(UploadTooLarge, match="larger than 11 bytes"):
        read_lines([body], max_bytes=11)


def test_a_line_that_is_not_json_names_what_is_wrong():
    with pytest.raises(InvalidInput) as err:
        parse_batch_line(RawLine(7, b'{"upload": "u1", "manifest": {'))
    assert "line 7" in err.value.message and "malformed JSON" in err.value.message
    assert err.value.errors[0]["path"] == "$"
    with pytest.raises(InvalidInput, match="line 2 is not a JSON object"):
        parse_batch_line(RawLine(2, b"[1, 2]"))
    with pytest.raises(InvalidInput, match="not UTF-8"):
        parse_batch_line(RawLine(3, b'{"upload": "\xff"}'))


def test_line_fields_and_manifest_problems_have_paths():
    with pytest.raises(InvalidInput) as err:
        parse_batch_line(RawLine(1, json.dumps({"manifest": {}, "colour": "red"}).encode()))
    assert {e["path"] for e in err.value.errors} == {"upload", "colour"}
    manifest = make_manifest()
    manifest["cameras"]["fixed"]["intrinsics"]["fx"] = -1
    line = {"upload": "u1", "manifest": manifest, "stills": {"fixed": None}}
    with pytest.raises(InvalidInput) as err:
        parse_batch_line(RawLine(4, json.dumps(line).encode()))
    assert "manifest.cameras.fixed.intrinsics.fx" in {e["path"] for e in err.value.errors}
    line["manifest"] = make_manifest()
    parsed = parse_batch_line(RawLine(4, json.dumps(line).encode()))
    assert parsed.line.upload == "u1" and parsed.line.stills.fixed is None
    assert parsed.manifest.instruction == make_manifest()["instruction"]


def spool(parts: Iterable[bytes], tmp_path: Path, max_video_bytes: int = 10**6):
    return asyncio.run(
        spool_upload(_chunks(parts), max_video_bytes=max_video_bytes, tmp_dir=tmp_path)
    )


def test_spooled_upload_is_hashed_sniffed_and_limited(small_video: Path, tmp_path: Path):
    import hashlib

    data = small_video.read_bytes()
    spooled = spool([data[i : i + 999] for i in range(0, len(data), 999)], tmp_path, len(data))
    assert spooled.kind == "video" and spooled.format == "mp4"
    assert spooled.sha256 == hashlib.sha256(data).hexdigest() and spooled.size == len(data)
    assert spooled.path.read_bytes() == data

    still = spool([PNG], tmp_path)
    assert (still.kind, still.format) == ("image", "png")
    with pytest.raises(UploadTooLarge):
        spool([data, b"\0"], tmp_path, len(data))
    with pytest.raises(UploadTooLarge, match=str(MAX_STILL_BYTES)):
        spool([PNG, bytes(MAX_STILL_BYTES)], tmp_path, 10 * MAX_STILL_BYTES)
    with pytest.raises(NotAVideoError, match="found text"):
        spool([b"hello, this is not a video"], tmp_path)
    with pytest.raises(NotAVideoError, match="empty"):
        spool([], tmp_path)
    leftovers = {p for p in tmp_path.iterdir() if p.name.startswith("dream-upload-")}
    assert leftovers == {spooled.path, still.path}  # refused bodies leave no file behind


def test_fingerprint_without_stills_equals_the_multipart_one_and_stills_change_it():
    manifest = parse_manifest(make_manifest())
    plain = request_fingerprint(manifest, "a" * 64)
    assert request_fingerprint(manifest, "a" * 64, {}) == plain
    with_still = request_fingerprint(manifest, "a" * 64, {"fixed_still": "b" * 64})
    assert with_still != plain
    assert with_still != request_fingerprint(manifest, "a" * 64, {"fixed_still": "c" * 64})


@pytest.fixture
def db_url(tmp_path: Path) -> str:
    url = f"sqlite:///{tmp_path}/t.db"
    upgrade_database(url)
    return url


def test_uploads_are_unique_per_tenant(db_url: str):
    from sqlalchemy.exc import IntegrityError

    with session_scope(db_url) as s:
        alice = repo.create_tenant(s, name="alice").id
        bob = repo.create_tenant(s, name="bob").id
    fields = {"sha256": "e" * 64, "size": 3, "kind": "video", "filename": "v.mp4", "key": "k"}
    with session_scope(db_url) as s:
        upload = repo.create_upload(s, tenant_id=alice, probe={}, **fields).id
        repo.create_upload(s, tenant_id=bob, probe={}, **fields)
    with pytest.raises(IntegrityError), session_scope(db_url) as s:
        repo.create_upload(s, tenant_id=alice, probe={}, **fields)
    with session_scope(db_url) as s:
        assert repo.get_upload(s, tenant_id=bob, upload_id=upload) is None
        assert repo.get_upload_by_sha256(s, tenant_id=alice, sha256="e" * 64).id == upload


def test_batch_progress_counts_shards_per_job_in_line_order(db_url: str):
    with session_scope(db_url) as s:
        tenant = repo.create_tenant(s, name="acme").id
        batch = repo.create_batch(s, tenant_id=tenant, line_count=3).id
        jobs = []
        for states in (["succeeded", "running"], ["succeeded"] * 3):
            job = Job(
                tenant_id=tenant,
                status="running",
                instruction="x",
                manifest={},
                dag=[],
                upload_key="k",
                upload_size=1,
                upload_sha256="0" * 64,
            )
            s.add(job)
            s.flush()
            for shard, state in enumerate(states):
                s.add(StageRun(job_id=job.id, stage="tamp", shard=shard, queue="tamp", state=state))
            jobs.append(job.id)
        repo.add_batch_line(s, batch_id=batch, line=1, status=202, job_id=jobs[1])
        repo.add_batch_line(s, batch_id=batch, line=2, status=422, errors=[{"path": "$"}])
        repo.add_batch_line(s, batch_id=batch, line=3, status=200, job_id=jobs[0], replayed=True)
    with session_scope(db_url) as s:
        progress = repo.batch_job_progress(s, batch_id=batch)
        assert [(p.job.id, p.shards, p.shards_succeeded) for p in progress] == [
            (jobs[1], 3, 3),
            (jobs[0], 2, 1),
        ]
        assert repo.get_batch(s, tenant_id="someone-else", batch_id=batch) is None
        assert [r.line for r in repo.list_batch_lines(s, batch_id=batch)] == [1, 2, 3]


def test_cli_batch_lines_from_a_capture_directory_are_deterministic(tmp_path: Path):
    for name, stills in (("b", ["fixed_camera.png"]), ("a", [])):
        d = tmp_path / "captures" / name
        d.mkdir(parents=True)
        (d / "capture.mp4").write_bytes(b"video " + name.encode())
        (d / "manifest.json").write_text(json.dumps(make_manifest(seed=ord(name))))
        for still in stills:
            (d / still).write_bytes(PNG)
    (tmp_path / "captures" / "notes").mkdir()
    jobs = local_batch_jobs(tmp_path / "captures")
    assert [j.label for j in jobs] == ["a", "b"]
    assert set(jobs[1].stills) == {"fixed_still"} and not jobs[0].stills

    uploads = {
        path: {"upload_id": f"id-{i}", "sha256": f"{i:064d}"}
        for i, path in enumerate([jobs[0].video, jobs[1].video, *jobs[1].stills.values()])
    }
    first = [batch_line(j, uploads) for j in jobs]
    assert first == [batch_line(j, uploads) for j in local_batch_jobs(tmp_path / "captures")]
    assert first[1]["stills"] == {"fixed": "id-2"} and first[1]["upload"] == "id-1"
    assert first[0]["idempotency_key"] != first[1]["idempotency_key"]

    listing = tmp_path / "batch.jsonl"
    listing.write_text(
        json.dumps({"video": "captures/a/capture.mp4", "manifest": "captures/a/manifest.json"})
        + "\n\n"
        + json.dumps({"video": "captures/nope.mp4", "manifest": {}})
        + "\n"
    )
    with pytest.raises(typer.BadParameter, match=r"batch\.jsonl:3: video .*nope\.mp4"):
        local_batch_jobs(listing)
