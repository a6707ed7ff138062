"""An idempotency key is bound to the stills of a multipart submission too (issue 18 item 8):
the same key with other stills is a conflict, not a replay of the first job."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from PIL import Image

from services.core.manifest import parse_manifest
from services.workers.executor import local_tenant_id, open_embedded
from services.workers.submission import (
    IdempotencyConflict,
    UploadedVideo,
    sha256_of_file,
    submit_job,
)
from tests.factories.manifest import make_manifest


def _png(colour: tuple[int, int, int]) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (8, 6), colour).save(buf, format="PNG")
    return buf.getvalue()


def test_the_same_key_with_other_stills_is_a_conflict(tmp_path: Path, small_video: Path):
    rt = open_embedded(tmp_path / "rt")
    manifest = parse_manifest(make_manifest(until="ingest"))
    video = UploadedVideo(
        small_video, small_video.name, small_video.stat().st_size, sha256_of_file(small_video)
    )

    def submit(stills):
        return submit_job(
            rt,
            tenant_id=local_tenant_id(rt),
            manifest=manifest,
            video=video,
            idempotency_key="capture-1",
            enqueue=lambda refs: None,
            stills=stills,
        )

    first = submit({"fixed_still": _png((10, 20, 30))})
    assert first.created
    again = submit({"fixed_still": _png((10, 20, 30))})
    assert (again.job_id, again.created) == (first.job_id, False)
    with pytest.raises(IdempotencyConflict):
        submit({"fixed_still": _png((200, 20, 30))})
    with pytest.raises(IdempotencyConflict):
        submit(None)

