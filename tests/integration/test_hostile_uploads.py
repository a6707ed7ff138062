"""Hostile uploads against the real API, Postgres, Redis and MinIO (issue 18 items 3 and 4): a
box bomb, a resolution bomb, a PNG bomb, an unknown `junk` part and a 64 MiB part header are
each answered 4xx with a JSON body naming the limit, and nothing is stored."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator

import httpx
import pytest
from sqlalchemy import func, select

from services.store.models import Job, Upload
from tests.factories.manifest import make_manifest
from tests.factories.video import make_box_bomb, make_resolution_bomb, png_bomb_bytes
from tests.integration.conftest import start_api, stop_process, wait_for
from tests.integration.helpers import post_raw_upload

BOUNDARY = "hostileboundary5c3f9a"
MULTIPART = {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}


def _stored(runtime, tenant) -> tuple[int, int]:
    """(uploads, jobs) of the tenant in Postgres."""
    with runtime.session() as s:
        uploads = s.scalar(select(func.count()).where(Upload.tenant_id == tenant.tenant_id))
        jobs = s.scalar(select(func.count()).where(Job.tenant_id == tenant.tenant_id))
    return uploads, jobs


def _part(name: str, data: bytes, filename: str | None = None) -> bytes:
    disposition = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
    return f"--{BOUNDARY}\r\nContent-Disposition: {disposition}\r\n\r\n".encode() + data + b"\r\n"


def _job_body(video: bytes, *extra: bytes) -> bytes:
    manifest = json.dumps(make_manifest()).encode()
    return (
        _part("video", video, "capture.mp4")
        + _part("manifest", manifest)
        + b"".join(extra)
        + f"--{BOUNDARY}--\r\n".encode()
    )


def test_box_bomb_is_refused_naming_the_box_cap(api, make_tenant, runtime, tmp_path):
    tenant = make_tenant()
    bomb = make_box_bomb(tmp_path / "boxes.mp4").read_bytes()
    r = post_raw_upload(api, tenant, bomb, "boxes.mp4")
    assert r.status_code == 422, r.text
    assert "more than 100000 top-level boxes" in r.json()["detail"]
    assert _stored(runtime, tenant) == (0, 0)


def test_resolution_bomb_is_refused_from_its_headers(api, make_tenant, runtime, tmp_path):
    tenant = make_tenant()
    bomb = make_resolution_bomb(tmp_path / "huge.avi").read_bytes()
    assert len(bomb) < 10_000
    r = post_raw_upload(api, tenant, bomb, "huge.avi")
    assert r.status_code == 422, r.text
    body = r.json()
    assert "16000x16000" in body["detail"] and "DREAM_MAX_VIDEO_PIXELS" in body["detail"]
    assert body["errors"][0]["limit"] == "DREAM_MAX_VIDEO_PIXELS"
    assert body["errors"][0]["value"] == 16000 * 16000
    # The job route refuses it too (its probe reads the same headers first).
    r = httpx.post(
        f"{api.url}/v1/jobs",
        content=_job_body(bomb),
        headers={**tenant.headers, **MULTIPART},
        timeout=60,
    )
    assert r.status_code == 422, r.text
    assert "DREAM_MAX_VIDEO_PIXELS" in r.json()["detail"]
    assert _stored(runtime, tenant) == (0, 0)


def test_png_bomb_is_refused_from_its_header(api, make_tenant, runtime, small_video):
    tenant = make_tenant()
    bomb = png_bomb_bytes((100_000, 100_000))
    r = post_raw_upload(api, tenant, bomb, "bomb.png")
    assert r.status_code == 422, r.text
    assert "DREAM_MAX_STILL_PIXELS" in r.json()["detail"]
    r = httpx.post(
        f"{api.url}/v1/jobs",
        content=_job_body(small_video.read_bytes(), _part("fixed_still", bomb, "fixed.png")),
        headers={**tenant.headers, **MULTIPART},
        timeout=60,
    )
    assert r.status_code == 422, r.text
    assert "fixed_still" in r.json()["detail"] and "DREAM_MAX_STILL_PIXELS" in r.json()["detail"]
    assert _stored(runtime, tenant) == (0, 0)


def test_chunked_body_with_a_junk_part_is_refused(api, make_tenant, runtime, small_video):
    tenant = make_tenant()
    body = _job_body(small_video.read_bytes(), _part("junk", b"x" * 4 * 1024 * 1024))

    def chunked() -> Iterator[bytes]:  # no Content-Length: Transfer-Encoding: chunked
        for start in range(0, len(body), 64 * 1024):
            yield body[start : start + 64 * 1024]

    r = httpx.post(
        f"{api.url}/v1/jobs",
        content=chunked(),
        headers={**tenant.headers, **MULTIPART},
        timeout=60,
    )
    assert r.status_code == 422, r.text
    assert "unknown form part 'junk'" in r.json()["detail"]
    assert _stored(runtime, tenant) == (0, 0)


def test_64_mib_part_header_is_refused(api, make_tenant, runtime):
    tenant = make_tenant()
    head = f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="video"; filename="'.encode()

    def header_bomb() -> Iterator[bytes]:  # generated, never on disk or in memory in full
        yield head
        for _ in range(1024):
            yield b"a" * 64 * 1024

    try:
        r = httpx.post(
            f"{api.url}/v1/jobs",
            content=header_bomb(),
            headers={**tenant.headers, **MULTIPART},
            timeout=60,
        )
    except httpx.HTTPError as exc:  # the server may close while the rest is still being sent
        raise AssertionError(f"no response to the header bomb: {exc!r}") from exc
    assert r.status_code == 413, r.text
    assert "part header is over the limit" in r.json()["detail"]
    assert _stored(runtime, tenant) == (0, 0)


@pytest.fixture(scope="module")
def tight_api(settings, tmp_path_factory):
    """An API whose probe gets 0.05 s (a child process cannot even start in that) and whose
    tenants may have one upload in flight."""
    server = start_api(
        tmp_path_factory.mktemp("tight-api"),
        DREAM_PROBE_TIMEOUT_S="0.05",
        DREAM_MAX_CONCURRENT_UPLOADS_PER_TENANT="1",
    )
    yield server
    stop_process(server.process)


def test_probe_time_limit_is_a_422_naming_it(tight_api, make_tenant, runtime, small_video):
    tenant = make_tenant()
    r = post_raw_upload(tight_api, tenant, small_video.read_bytes(), "capture.mp4")
    assert r.status_code == 422, r.text
    assert "could not probe the video within 0.05 s" in r.json()["detail"]
    assert _stored(runtime, tenant) == (0, 0)


def test_concurrent_uploads_beyond_the_tenant_cap_get_429(tight_api, make_tenant, runtime):
    tenant, other = make_tenant(), make_tenant()
    release, started, answers = threading.Event(), threading.Event(), []
    still = png_bomb_bytes((8, 8))  # only its header is ever read

    def slow_body() -> Iterator[bytes]:  # holds its upload slot until released
        yield still[:16]
        started.set()
        release.wait(timeout=30)
        yield still[16:]

    def refused_while_held() -> httpx.Response | None:
        r = post_raw_upload(tight_api, tenant, still, "s.png")
        return r if r.status_code == 429 else None

    def first_upload() -> None:
        answers.append(
            httpx.post(
                f"{tight_api.url}/v1/uploads",
                content=slow_body(),
                headers={**tenant.headers, "Content-Type": "application/octet-stream"},
                timeout=60,
            )
        )

    thread = threading.Thread(target=first_upload)
    thread.start()
    try:
        assert started.wait(timeout=10)
        second = wait_for(refused_while_held, timeout=10, what="a 429 while one is in flight")
        assert second.headers["Retry-After"]
        assert "DREAM_MAX_CONCURRENT_UPLOADS_PER_TENANT" in second.json()["detail"]
        # Another tenant is not held up by this one.
        assert post_raw_upload(tight_api, other, still, "o.png").status_code == 201
    finally:
        release.set()
        thread.join(timeout=30)
    assert answers and answers[0].status_code == 201, answers
