"""Streaming multipart parsing of a job upload: the video part goes to a temporary file while
it is counted, hashed and sniffed, so an oversized or non-video upload is refused before it is
buffered in full (memory stays flat whatever the file size). Part headers are capped, unknown
parts refused, every byte counted against one limit, and disk writes run off the event loop;
stills are refused above a pixel limit read from their header; uploads per tenant are capped
across API processes (upload_slots.py).
Object parts (`object_mesh.<name>`, `object_video.<name>`) stream to files of their own, their
bytes counted with the video's against the upload limit, each sniffed."""

from __future__ import annotations

import hashlib
import io
import re
import tempfile
import warnings
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path

from PIL import Image
from python_multipart.multipart import MultipartParser, MultipartState, parse_options_header
from starlette.concurrency import run_in_threadpool

from services.api.upload_slots import TooManyUploads, UploadSlots  # noqa: F401 (re-exported)
from services.assets.uploaded import sniff_mesh
from services.core.errors import DreamError, InvalidInput, NotAVideoError
from services.reconstruction.frames import (
    SNIFF_BYTES,
    VideoLimits,
    describe_bytes,
    sniff_video_container,
)
from services.settings import Settings

# Multipart framing and the manifest ride on top of the video; allow this much beyond the limit.
FRAMING_ALLOWANCE = 1024 * 1024
# Optional deployment-camera stills (fixed and wrist camera at the capture joints): PNG or JPEG.
STILL_PARTS = ("fixed_still", "wrist_still")
MAX_STILL_BYTES = 20 * 1024 * 1024
_IMAGE_MAGIC = {b"\x89PNG\r\n\x1a\n": "png", b"\xff\xd8\xff": "jpeg"}
# A still is refused above this many pixels, read from its header before any decoding (PIL's
# own bomb check starts at 89 MP and only warns until 179 MP).
MAX_STILL_PIXELS = 50_000_000
# The header section of one part (Content-Disposition, Content-Type, ...); python-multipart
# also caps each header line (MAX_PART_HEADER_LINE) and the header count.
MAX_PART_HEADER_BYTES = 16 * 1024
MAX_PART_HEADER_LINE = 4096
MAX_PART_HEADERS = 8
KNOWN_PARTS = ("video", "manifest", *STILL_PARTS, "object_mesh.<name>", "object_video.<name>")
# A user's object: a mesh file or a short orbit video, named by objects[].asset "upload:<name>".
OBJECT_PART = re.compile(r"^object_(mesh|video)\.([A-Za-z0-9_-]{1,64})$")
MAX_OBJECT_PARTS = 16
# Parsing (which writes and hashes the video) runs in a worker thread on batches this large.
PARSE_BATCH_BYTES = 64 * 1024


def sniff_image(head: bytes) -> str | None:
    """ "png" or "jpeg" from the first bytes, else None."""
    for magic, kind in _IMAGE_MAGIC.items():
        if head.startswith(magic):
            return kind
    return None


class UploadTooLarge(DreamError):
    """Maps to HTTP 413."""


def check_still_pixels(data: bytes, *, name: str, max_pixels: int = MAX_STILL_PIXELS) -> None:
    """Refuse a PNG/JPEG still whose header declares more than max_pixels (InvalidInput naming
    the limit) or whose header cannot be read; nothing beyond the header is decoded."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as image:  # lazy: reads the header only
                width, height = image.size
    except Image.DecompressionBombError:
        width = height = None
    except Exception as exc:  # PIL raises many types for a broken header
        raise InvalidInput(
            f"{name} has an unreadable image header: {exc}",
            errors=[{"path": f"body.{name}", "message": "unreadable image header"}],
        ) from None
    pixels = None if width is None else width * height
    if pixels is None or pixels > max_pixels:
        size = "more than 179M" if pixels is None else f"{width}x{height} = {pixels}"
        message = (
            f"{name} is {size} pixels, over the limit of {max_pixels} pixels "
            "(DREAM_MAX_STILL_PIXELS)"
        )
        raise InvalidInput(
            message,
            errors=[
                {
                    "path": f"body.{name}",
                    "message": message,
                    "limit": "DREAM_MAX_STILL_PIXELS",
                    "value": pixels,
                }
            ],
        )


def video_limits(settings: Settings) -> VideoLimits:
    """The probe limits of these settings (DREAM_MAX_VIDEO_*, DREAM_PROBE_*)."""
    return VideoLimits(
        max_pixels=settings.max_video_pixels,
        max_duration_s=settings.max_video_duration_s,
        max_frames=settings.max_video_frames,
        probe_timeout_s=settings.probe_timeout_s,
        probe_memory_bytes=settings.probe_memory_bytes,
    )


# Shared by every API process through the broker's Redis (services/api/upload_slots.py).
UPLOAD_SLOTS = UploadSlots()


@dataclass
class ParsedUpload:
    manifest: bytes
    video_path: Path
    filename: str
    size: int
    sha256: str
    stills: dict[str, bytes] = field(default_factory=dict)
    objects: dict[str, ObjectPart] = field(default_factory=dict)

    def discard(self) -> None:
        """Deletes the local files (the video and the object parts)."""
        self.video_path.unlink(missing_ok=True)
        for part in self.objects.values():
            part.path.unlink(missing_ok=True)


@dataclass
class ObjectPart:
    """An object part on local disk: `object_mesh.<name>` / `object_video.<name>`, its sniffed
    format ("glb", "obj", ... for a mesh; "mp4", "matroska", ... for a video), size, sha256."""

    part: str
    path: Path
    filename: str
    size: int
    sha256: str
    format: str

    @property
    def kind(self) -> str:
        return OBJECT_PART.match(self.part).group(1)

    @property
    def name(self) -> str:
        return OBJECT_PART.match(self.part).group(2)


class _ObjectSpool:
    def __init__(self, tmp_dir: Path | None, part: str, filename: str) -> None:
        self.part, self.filename = part, filename
        self.tmp = tempfile.NamedTemporaryFile(prefix="dream-object-", dir=tmp_dir, delete=False)
        self.path = Path(self.tmp.name)
        self.size = 0
        self.hash = hashlib.sha256()
        self.head = b""
        self.format: str | None = None

    def write(self, chunk: bytes) -> None:
        self.size += len(chunk)
        self.hash.update(chunk)
        if len(self.head) < 4096:
            self.head += chunk[: 4096 - len(self.head)]
        self.tmp.write(chunk)

    def sniff(self) -> Exception | None:
        """None when the bytes are what the part says, else the error naming the part."""
        self.tmp.close()
        found = describe_bytes(self.head[:SNIFF_BYTES])
        if self.part.startswith("object_video."):
            self.format = sniff_video_container(self.head[:SNIFF_BYTES])
            if self.format is None:
                return NotAVideoError(
                    f"{self.part} is not a video: found {found}",
                    errors=[{"path": f"body.{self.part}", "message": "not a video"}],
                )
            return None
        self.format = sniff_mesh(self.head, self.filename)
        if self.format is None:
            return InvalidInput(
                f"{self.part} is not a mesh (GLB, glTF, OBJ, PLY, STL): found {found}",
                errors=[{"path": f"body.{self.part}", "message": "not a mesh"}],
            )
        return None

    def done(self) -> ObjectPart:
        return ObjectPart(
            self.part, self.path, self.filename, self.size, self.hash.hexdigest(), self.format
        )


@dataclass
class _Part:
    name: str = ""
    filename: str = ""
    headers: dict[str, bytes] = field(default_factory=dict)


class _State:
    def __init__(
        self, tmp_dir: Path | None, max_video: int, max_manifest: int, max_still_pixels: int
    ) -> None:
        self.max_video, self.max_manifest = max_video, max_manifest
        self.max_still_pixels = max_still_pixels
        self.header_bytes = 0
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
        self.objects: dict[str, _ObjectSpool] = {}
        self.object_bytes = 0
        self.tmp_dir = tmp_dir
        self.error: Exception | None = None

    # --- parser callbacks (errors are stored, then raised after write() returns) -------------
    def on_part_begin(self) -> None:
        self.part = _Part()
        self.header_bytes = 0

    def _count_header(self, n: int) -> bool:
        self.header_bytes += n
        if self.header_bytes > MAX_PART_HEADER_BYTES and self.error is None:
            self.error = UploadTooLarge(
                f"a part's headers are larger than the limit of {MAX_PART_HEADER_BYTES} bytes"
            )
        return self.error is None

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        if self._count_header(end - start):
            self._hname += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        if self._count_header(end - start):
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
        elif OBJECT_PART.match(self.part.name):
            if self.part.name in self.objects:
                self.error = InvalidInput(f"more than one {self.part.name!r} part")
            elif len(self.objects) >= MAX_OBJECT_PARTS:
                self.error = InvalidInput(f"more than {MAX_OBJECT_PARTS} object parts")
            else:
                spool = _ObjectSpool(self.tmp_dir, self.part.name, self.part.filename)
                self.objects[self.part.name] = spool
        elif self.error is None:
            self.error = InvalidInput(
                f"unknown form part {self.part.name!r}: the parts are {', '.join(KNOWN_PARTS)}",
                errors=[{"path": f"body.{self.part.name}", "message": "unknown part"}],
            )

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self.error is not None:
            return
        chunk = data[start:end]
        if self.part.name == "video":
            self.video_size += len(chunk)
            if self.video_size + self.object_bytes > self.max_video:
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
        elif self.part.name in self.objects:
            self.object_bytes += len(chunk)
            if self.video_size + self.object_bytes > self.max_video:
                self.error = UploadTooLarge(
                    f"the video and object parts are larger than the limit of {self.max_video} "
                    "bytes together"
                )
                return
            self.objects[self.part.name].write(chunk)

    def on_part_end(self) -> None:
        if self.part.name == "video" and not self.sniffed and self.error is None:
            self._sniff()
        if self.part.name in self.objects and self.error is None:
            self.error = self.objects[self.part.name].sniff()
        if self.part.name in STILL_PARTS and self.error is None:
            head = bytes(self.stills[self.part.name][:16])
            if sniff_image(head) is None:
                self.error = InvalidInput(
                    f"{self.part.name} is not a PNG or JPEG image: found {describe_bytes(head)}",
                    errors=[{"path": f"body.{self.part.name}", "message": "not an image"}],
                )
            else:
                try:
                    check_still_pixels(
                        bytes(self.stills[self.part.name]),
                        name=self.part.name,
                        max_pixels=self.max_still_pixels,
                    )
                except InvalidInput as exc:
                    self.error = exc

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
        for spool in self.objects.values():
            spool.tmp.close()
            spool.path.unlink(missing_ok=True)


async def parse_job_upload(
    content_type: str,
    content_length: str | None,
    body: AsyncIterator[bytes],
    *,
    max_video_bytes: int,
    max_manifest_bytes: int,
    tmp_dir: Path | None = None,
    max_still_pixels: int = MAX_STILL_PIXELS,
) -> ParsedUpload:
    """Reads a multipart/form-data body with parts `video` (file) and `manifest` (JSON), and
    optionally `fixed_still` / `wrist_still` (PNG or JPEG of the deployment cameras at the
    capture joints, at most max_still_pixels each) and object parts `object_mesh.<name>` /
    `object_video.<name>` (sniffed; their bytes and the video's share max_video_bytes). Any
    other part, part headers over MAX_PART_HEADER_BYTES, or a body (every byte of every
    part, declared or streamed) over the video, manifest and still limits plus
    FRAMING_ALLOWANCE are refused. Raises UploadTooLarge, NotAVideoError or InvalidInput; the
    caller deletes the files (ParsedUpload.discard)."""
    body_limit = (
        max_video_bytes
        + max_manifest_bytes
        + FRAMING_ALLOWANCE
        + len(STILL_PARTS) * MAX_STILL_BYTES
    )
    if content_length is not None:
        try:
            declared = int(content_length)
        except ValueError:
            raise InvalidInput("Content-Length is not a number") from None
        if declared > body_limit:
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
    state = _State(tmp_dir, max_video_bytes, max_manifest_bytes, max_still_pixels)
    parser = MultipartParser(
        boundary,
        state.callbacks(),
        max_header_count=MAX_PART_HEADERS,
        max_header_size=MAX_PART_HEADER_LINE,
    )
    received = 0
    pending: list[bytes] = []
    pending_bytes = 0

    def feed(chunks: list[bytes]) -> None:  # in a worker thread: writes and hashes the video
        for piece in chunks:
            parser.write(piece)
            if state.error is not None:
                return

    try:
        async for chunk in body:
            received += len(chunk)
            if received > body_limit:
                raise UploadTooLarge(
                    f"request body is larger than the upload limit of {body_limit} bytes"
                )
            pending.append(chunk)
            pending_bytes += len(chunk)
            if pending_bytes >= PARSE_BATCH_BYTES:
                await run_in_threadpool(feed, pending)
                pending, pending_bytes = [], 0
            if state.error is not None:
                raise state.error
        await run_in_threadpool(feed, pending)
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
            {name: spool.done() for name, spool in state.objects.items()},
        )
    except BaseException as exc:
        state.discard()
        if isinstance(exc, DreamError):
            raise
        if exc.__class__.__name__.endswith("ParseError"):
            if str(exc).startswith("Maximum header"):
                raise UploadTooLarge(
                    f"a part header is over the limit ({MAX_PART_HEADERS} headers of at "
                    f"most {MAX_PART_HEADER_LINE} bytes): {exc}"
                ) from None
            raise InvalidInput(f"malformed multipart body: {exc}") from None
        raise
