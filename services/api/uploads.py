"""Streaming multipart parsing of a job upload: the video part goes to a temporary file while
it is counted, hashed and sniffed, so an oversized or non-video upload is refused before it is
buffered in full (memory stays flat whatever the file size)."""

from __future__ import annotations

import hashlib
import tempfile
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path

from python_multipart.multipart import MultipartParser, MultipartState, parse_options_header

from services.core.errors import DreamError, InvalidInput, NotAVideoError
from services.reconstruction.frames import SNIFF_BYTES, describe_bytes, sniff_video_container

# Multipart framing and the manifest ride on top of the video; allow this much beyond the limit.
FRAMING_ALLOWANCE = 1024 * 1024
# Optional deployment-camera stills (fixed and wrist camera at the capture joints): PNG or JPEG.
STILL_PARTS = ("fixed_still", "wrist_still")
MAX_STILL_BYTES = 20 * 1024 * 1024
_IMAGE_MAGIC = {b"\x89PNG\r\n\x1a\n": "png", b"\xff\xd8\xff": "jpeg"}


def sniff_image(head: bytes) -> str | None:
    """ "png" or "jpeg" from the first bytes, else None."""
    for magic, kind in _IMAGE_MAGIC.items():
        if head.startswith(magic):
            return kind
    return None


class UploadTooLarge(DreamError):
    """Maps to HTTP 413."""


@dataclass
class ParsedUpload:
    manifest: bytes
    video_path: Path
    filename: str
    size: int
    sha256: str
    stills: dict[str, bytes] = field(default_factory=dict)


@dataclass
class _Part:
    name: str = ""
    filename: str = ""
    headers: dict[str, bytes] = field(default_factory=dict)


class _State:
    def __init__(self, tmp_dir: Path | None, max_video: int, max_manifest: int) -> None:
        self.max_video, self.max_manifest = max_video, max_manifest
        self.tmp = tempfile.NamedTemporaryFile(prefix="dream-upload-", dir=tmp_dir, delete=False)
        self.path = Path(self.tmp.name)
        self.part = _Part()
        self._hname = b""
        self._hvalue = b""
        self.video_seen = False
        self.video_size = 0
        self.video_hash = hashlib.sha256()
        self.head = b""
        self.sniffed = False
        self.manifest = bytearray()
        self.manifest_seen = False
        self.stills: dict[str, bytearray] = {}
        self.error: Exception | None = None

    # --- parser callbacks (errors are stored, then raised after write() returns) -------------
    def on_part_begin(self) -> None:
        self.part = _Part()

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._hname += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._hvalue += data[start:end]

    def on_header_end(self) -> None:
        self.part.headers[self._hname.decode("latin-1").lower()] = self._hvalue
        self._hname, self._hvalue = b"", b""

    def on_headers_finished(self) -> None:
        _, options = parse_options_header(self.part.headers.get("content-disposition", b""))
        self.part.name = options.get(b"name", b"").decode("utf-8", "replace")
        self.part.filename = options.get(b"filename", b"").decode("utf-8", "replace")
        if self.part.name == "video":
            if self.video_seen:
                self.error = InvalidInput("more than one 'video' part")
            self.video_seen = True
            self.filename = self.part.filename or "video"
        elif self.part.name == "manifest":
            self.manifest_seen = True
        elif self.part.name in STILL_PARTS:
            if self.part.name in self.stills:
                self.error = InvalidInput(f"more than one {self.part.name!r} part")
            self.stills[self.part.name] = bytearray()

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self.error is not None:
            return
        chunk = data[start:end]
        if self.part.name == "video":
            self.video_size += len(chunk)
            if self.video_size > self.max_video:
                self.error = UploadTooLarge(
                    f"video is larger than the limit of {self.max_video} bytes"
                )
                return
            if not self.sniffed:
                self.head += chunk[: SNIFF_BYTES - len(self.head)]
                if len(self.head) >= SNIFF_BYTES:
                    self._sniff()
            self.video_hash.update(chunk)
            self.tmp.write(chunk)
        elif self.part.name == "manifest":
            self.manifest += chunk
            if len(self.manifest) > self.max_manifest:
                self.error = UploadTooLarge(f"manifest is larger than {self.max_manifest} bytes")
        elif self.part.name in STILL_PARTS:
            buf = self.stills[self.part.name]
            buf += chunk
            if len(buf) > MAX_STILL_BYTES:
                self.error = UploadTooLarge(
                    f"{self.part.name} is larger than {MAX_STILL_BYTES} bytes"
                )

    def on_part_end(self) -> None:
        if self.part.name == "video" and not self.sniffed and self.error is None:
            self._sniff()
        if self.part.name in STILL_PARTS and self.error is None:
            head = bytes(self.stills[self.part.name][:16])
            if sniff_image(head) is None:
                self.error = InvalidInput(
                    f"{self.part.name} is not a PNG or JPEG image: found {describe_bytes(head)}",
                    errors=[{"path": f"body.{self.part.name}", "message": "not an image"}],
                )

    def _sniff(self) -> None:
        self.sniffed = True
        if sniff_video_container(self.head) is None:
            self.error = NotAVideoError(f"not a video: found {describe_bytes(self.head)}")

    def callbacks(self) -> dict:
        return {
            name: getattr(self, name)
            for name in (
                "on_part_begin",
                "on_header_field",
                "on_header_value",
                "on_header_end",
                "on_headers_finished",
                "on_part_data",
                "on_part_end",
            )
        }

    def discard(self) -> None:
        self.tmp.close()
        self.path.unlink(missing_ok=True)


async def parse_job_upload(
    content_type: str,
    content_length: str | None,
    body: AsyncIterator[bytes],
    *,
    max_video_bytes: int,
    max_manifest_bytes: int,
    tmp_dir: Path | None = None,
) -> ParsedUpload:
    """Reads a multipart/form-data body with parts `video` (file) and `manifest` (JSON), and
    optionally `fixed_still` / `wrist_still` (PNG or JPEG of the deployment cameras at the
    capture joints). Raises UploadTooLarge, NotAVideoError or InvalidInput; the caller
    deletes video_path."""
    if content_length is not None:
        try:
            declared = int(content_length)
        except ValueError:
            raise InvalidInput("Content-Length is not a number") from None
        limit = max_video_bytes + max_manifest_bytes + FRAMING_ALLOWANCE
        if declared > limit + len(STILL_PARTS) * MAX_STILL_BYTES:
            raise UploadTooLarge(
                f"request body of {declared} bytes exceeds the upload limit "
                f"of {max_video_bytes} bytes"
            )
    mime, options = parse_options_header(content_type or "")
    boundary = options.get(b"boundary")
    if mime != b"multipart/form-data" or not boundary:
        raise InvalidInput(
            "expected multipart/form-data with parts 'video' and 'manifest'",
            errors=[{"path": "body", "message": f"content type is {content_type!r}"}],
        )
    state = _State(tmp_dir, max_video_bytes, max_manifest_bytes)
    parser = MultipartParser(boundary, state.callbacks())
    try:
        async for chunk in body:
            parser.write(chunk)
            if state.error is not None:
                raise state.error
        parser.finalize()
        if state.error is not None:
            raise state.error
        if parser.state != MultipartState.END:  # finalize() does not check this itself
            raise InvalidInput("multipart body ended before its closing boundary (truncated?)")
        missing = [
            n
            for n, seen in (("video", state.video_seen), ("manifest", state.manifest_seen))
            if not seen
        ]
        if missing:
            raise InvalidInput(
                f"missing form part(s): {', '.join(missing)}",
                errors=[{"path": f"body.{n}", "message": "field required"} for n in missing],
            )
        if state.video_size == 0:
            raise NotAVideoError("not a video: found empty file")
        state.tmp.close()
        return ParsedUpload(
            bytes(state.manifest),
            state.path,
            state.filename,
            state.video_size,
            state.video_hash.hexdigest(),
            {name: bytes(data) for name, data in state.stills.items()},
        )
    except BaseException as exc:
        state.discard()
        if isinstance(exc, DreamError):
            raise
        if exc.__class__.__name__.endswith("ParseError"):
            raise InvalidInput(f"malformed multipart body: {exc}") from None
        raise
