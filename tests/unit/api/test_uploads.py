"""Unit tests of the streaming multipart parser of job uploads (services/api/uploads.py): the
body arrives as an async iterator of chunks, as from Starlette's request.stream()."""

from __future__ import annotations

import asyncio
import hashlib
import json
from collections.abc import AsyncIterator, Iterable
from pathlib import Path

import pytest

from services.api.uploads import (
    FRAMING_ALLOWANCE,
    MAX_PART_HEADER_BYTES,
    MAX_STILL_BYTES,
    MAX_STILL_PIXELS,
    STILL_PARTS,
    TooManyUploads,
    UploadSlots,
    UploadTooLarge,
    check_still_pixels,
    parse_job_upload,
)
from services.core.errors import InvalidInput, NotAVideoError
from tests.factories.manifest import make_manifest
from tests.factories.video import png_bomb_bytes

BOUNDARY = "dreamtestboundary7MA4YWxkTrZu0gW"
CONTENT_TYPE = f"multipart/form-data; boundary={BOUNDARY}"
PNG = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(2000)
MB = 1024 * 1024


def file_part(name: str, data: bytes, filename: str, content_type: str) -> bytes:
    return (f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"{name}\"; "
            f"filename=\"{filename}\"\r\nContent-Type: {content_type}\r\n\r\n").encode() + \
        data + b"\r\n"


def field_part(name: str, value: bytes) -> bytes:
    return (f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n"
            ).encode() + value + b"\r\n"


def make_body(*parts: bytes) -> bytes:
    return b"".join(parts) + f"--{BOUNDARY}--\r\n".encode()


def make_job_body(video: bytes, manifest: bytes | None = None, filename="capture.mp4") -> bytes:
    manifest = json.dumps(make_manifest()).encode() if manifest is None else manifest
    return make_body(file_part("video", video, filename, "video/mp4"),
                     field_part("manifest", manifest))


class Body:
    """An async chunk stream over `data` that remembers how much was read."""

    def __init__(self, data: bytes, chunk: int = 64 * 1024) -> None:
        self.data, self.chunk, self.read = data, chunk, 0

    async def __aiter__(self) -> AsyncIterator[bytes]:
        for start in range(0, len(self.data), self.chunk):
            piece = self.data[start:start + self.chunk]
            self.read += len(piece)
            yield piece


def parse(body: Body | Iterable[bytes], tmp_dir: Path, *, content_type: str = CONTENT_TYPE,
          content_length: str | None = None, max_video: int = 64 * MB,
          max_manifest: int = MB):
    return asyncio.run(parse_job_upload(
        content_type, content_length, body.__aiter__(), max_video_bytes=max_video,
        max_manifest_bytes=max_manifest, tmp_dir=tmp_dir))


@pytest.mark.parametrize("chunk", [97, 64 * 1024], ids=["tiny-chunks", "64k-chunks"])
def test_happy_path_streams_the_video_to_a_temp_file(video_bytes, tmp_dir, chunk):
    manifest = json.dumps(make_manifest()).encode()
    data = make_job_body(video_bytes, manifest)
    upload = parse(Body(data, chunk), tmp_dir, content_length=str(len(data)))
    assert upload.size == len(video_bytes)
    assert upload.sha256 == hashlib.sha256(video_bytes).hexdigest()
    assert upload.filename == "capture.mp4"
    assert upload.manifest == manifest
    assert upload.video_path.parent == tmp_dir
    assert upload.video_path.read_bytes() == video_bytes
    assert list(tmp_dir.iterdir()) == [upload.video_path]


def test_part_order_does_not_matter(video_bytes, tmp_dir):
    manifest = b'{"instruction": "x"}'
    data = make_body(field_part("manifest", manifest),
                     file_part("video", video_bytes, "c.mov", "video/quicktime"))
    upload = parse(Body(data), tmp_dir)
    assert (upload.manifest, upload.size, upload.filename) == (manifest, len(video_bytes), "c.mov")


def test_declared_length_over_the_limit_is_refused_before_reading(tmp_dir):
    body = Body(make_job_body(b"\x00" * 100))
    # The body may also carry the two optional stills.
    too_long = 1000 + 500 + FRAMING_ALLOWANCE + len(STILL_PARTS) * MAX_STILL_BYTES + 1
    with pytest.raises(UploadTooLarge, match=f"{too_long} bytes exceeds"):
        parse(body, tmp_dir, content_length=str(too_long), max_video=1000, max_manifest=500)
    assert body.read == 0
    assert list(tmp_dir.iterdir()) == []


def test_declared_length_at_the_limit_is_read(video_bytes, tmp_dir):
    data = make_job_body(video_bytes)
    limit = len(video_bytes) + MB + FRAMING_ALLOWANCE
    upload = parse(Body(data), tmp_dir, content_length=str(limit), max_video=len(video_bytes))
    assert upload.size == len(video_bytes)


def test_streamed_video_over_the_limit_is_refused_and_deleted(video_bytes, tmp_dir):
    limit = len(video_bytes) // 3
    body = Body(make_job_body(video_bytes), chunk=4096)
    with pytest.raises(UploadTooLarge, match=f"limit of {limit} bytes"):
        parse(body, tmp_dir, content_length=None, max_video=limit)
    assert body.read < len(body.data)  # stopped early, not buffered in full
    assert list(tmp_dir.iterdir()) == []


def test_oversized_manifest_is_refused(video_bytes, tmp_dir):
    with pytest.raises(UploadTooLarge, match="manifest is larger than 100 bytes"):
        parse(Body(make_job_body(video_bytes, b"{" + b" " * 200 + b"}")), tmp_dir,
              max_manifest=100)
    assert list(tmp_dir.iterdir()) == []


def test_png_video_part_is_not_a_video(tmp_dir):
    with pytest.raises(NotAVideoError, match="PNG") as info:
        parse(Body(make_job_body(PNG, filename="photo.mp4")), tmp_dir)
    assert info.value.message.startswith("not a video: found ")
    assert list(tmp_dir.iterdir()) == []


def test_short_text_video_part_is_sniffed_at_part_end(tmp_dir):
    with pytest.raises(NotAVideoError, match="text"):
        parse(Body(make_job_body(b"hello, I am not a video")), tmp_dir)


def test_empty_video_part_is_not_a_video(tmp_dir):
    with pytest.raises(NotAVideoError, match="empty file"):
        parse(Body(make_job_body(b"")), tmp_dir)
    assert list(tmp_dir.iterdir()) == []


def test_missing_manifest_part(video_bytes, tmp_dir):
    data = make_body(file_part("video", video_bytes, "capture.mp4", "video/mp4"))
    with pytest.raises(InvalidInput, match=r"missing form part\(s\): manifest") as info:
        parse(Body(data), tmp_dir)
    assert info.value.errors == [{"path": "body.manifest", "message": "field required"}]
    assert list(tmp_dir.iterdir()) == []


def test_missing_both_parts(tmp_dir):
    with pytest.raises(InvalidInput, match="video, manifest"):
        parse(Body(make_body(field_part("other", b"x"))), tmp_dir)


def test_two_video_parts_are_refused(video_bytes, tmp_dir):
    data = make_body(file_part("video", video_bytes, "a.mp4", "video/mp4"),
                     file_part("video", video_bytes, "b.mp4", "video/mp4"),
                     field_part("manifest", b"{}"))
    with pytest.raises(InvalidInput, match="more than one 'video' part"):
        parse(Body(data), tmp_dir)
    assert list(tmp_dir.iterdir()) == []


@pytest.mark.parametrize("content_type", [
    "application/json", "multipart/form-data", "multipart/mixed; boundary=abc", "",
])
def test_wrong_content_type_is_invalid_input(video_bytes, tmp_dir, content_type):
    body = Body(make_job_body(video_bytes))
    with pytest.raises(InvalidInput, match="expected multipart/form-data") as info:
        parse(body, tmp_dir, content_type=content_type)
    assert info.value.errors[0]["path"] == "body"
    assert body.read == 0
    assert list(tmp_dir.iterdir()) == []


def test_non_numeric_content_length_is_invalid_input(tmp_dir):
    with pytest.raises(InvalidInput, match="Content-Length is not a number"):
        parse(Body(b""), tmp_dir, content_length="lots")


@pytest.mark.parametrize("data", [
    b"garbage",
    f"--{BOUNDARY}\r\nno colon in this header\r\n\r\nxx".encode(),
    b"--someotherboundary\r\n",
], ids=["no-boundary", "bad-header", "other-boundary"])
def test_malformed_multipart_is_invalid_input(tmp_dir, data):
    with pytest.raises(InvalidInput, match="malformed multipart body"):
        parse(Body(data), tmp_dir)
    assert list(tmp_dir.iterdir()) == []


def test_body_cut_off_before_the_closing_boundary_is_refused(video_bytes, tmp_dir):
    data = make_body(field_part("manifest", b"{}"),
                     file_part("video", video_bytes, "capture.mp4", "video/mp4"))
    with pytest.raises(InvalidInput):
        parse(Body(data[: len(data) // 2]), tmp_dir)
    assert list(tmp_dir.iterdir()) == []


# --- hostile bodies: unknown parts, header bombs, one total limit, still pixel bombs, slots ---


def test_unknown_part_is_refused_naming_it(video_bytes, tmp_dir):
    body = make_body(file_part("video", video_bytes, "capture.mp4", "video/mp4"),
                     field_part("manifest", json.dumps(make_manifest()).encode()),
                     field_part("junk", b"x" * 1000))
    with pytest.raises(InvalidInput, match="unknown form part 'junk'"):
        parse(Body(body), tmp_dir)
    assert list(tmp_dir.iterdir()) == []


def test_junk_part_is_refused_before_it_is_read(video_bytes, tmp_dir):
    junk = field_part("junk", b"x" * 8 * MB)
    body = Body(make_body(junk, file_part("video", video_bytes, "capture.mp4", "video/mp4")))
    with pytest.raises(InvalidInput, match="unknown form part 'junk'"):
        parse(body, tmp_dir)
    assert body.read < MB


def test_every_byte_counts_against_one_limit(video_bytes, tmp_dir):
    # A chunked body (no Content-Length) whose bytes exceed the total: refused while streaming.
    max_video, max_manifest = len(video_bytes), MB
    total = max_video + max_manifest + FRAMING_ALLOWANCE + len(STILL_PARTS) * MAX_STILL_BYTES
    body = Body(make_job_body(video_bytes) + b"\r\n" * (total // 2 + 1))
    with pytest.raises(UploadTooLarge, match=f"upload limit of {total} bytes"):
        parse(body, tmp_dir, max_video=max_video, max_manifest=max_manifest)
    assert body.read <= total + 64 * 1024


def test_long_part_header_line_is_refused(tmp_dir):
    data = (f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"video\"; filename=\""
            ).encode() + b"a" * 8 * MB
    body = Body(data)
    with pytest.raises(UploadTooLarge, match="part header is over the limit"):
        parse(body, tmp_dir)
    assert body.read < MB


def test_many_header_lines_are_capped_in_total(tmp_dir):
    lines = b"".join(f"X-Pad-{i}: {'v' * 3000}\r\n".encode() for i in range(7))
    data = (f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"video\"\r\n").encode() + lines
    with pytest.raises(UploadTooLarge, match=f"limit of {MAX_PART_HEADER_BYTES} bytes"):
        parse(Body(data + b"\r\n" + PNG), tmp_dir)


def test_still_pixel_bomb_is_refused_from_its_header(video_bytes, tmp_dir):
    body = make_body(file_part("video", video_bytes, "capture.mp4", "video/mp4"),
                     field_part("manifest", json.dumps(make_manifest()).encode()),
                     file_part("fixed_still", png_bomb_bytes((12_000, 12_000)), "f.png",
                               "image/png"))
    with pytest.raises(InvalidInput, match="fixed_still is 12000x12000 = 144000000 pixels"):
        parse(Body(body), tmp_dir)


@pytest.mark.parametrize("size", [(8000, 8000), (100_000, 100_000)])
def test_check_still_pixels_names_the_limit(size):
    with pytest.raises(InvalidInput, match="DREAM_MAX_STILL_PIXELS") as caught:
        check_still_pixels(png_bomb_bytes(size), name="fixed_still")
    assert caught.value.errors[0]["limit"] == "DREAM_MAX_STILL_PIXELS"
    check_still_pixels(png_bomb_bytes((4000, 3000)), name="fixed_still")  # 12 MP: fine
    assert MAX_STILL_PIXELS < 179_000_000


def test_upload_slots_cap_a_tenant_and_free_on_exit():
    slots = UploadSlots()
    with slots.hold("a", 2), slots.hold("a", 2):
        with pytest.raises(TooManyUploads, match=r"limit .* is 2") as caught, slots.hold("a", 2):
            pass
        assert caught.value.status_code == 429 and caught.value.retry_after_s > 0
        with slots.hold("b", 2):  # another tenant is not affected
            pass
    with slots.hold("a", 2):  # freed again
        pass
