"""The `ingest` stage's pure logic: recognise and probe the uploaded capture video, then keep
the sharpest frame of each time window as a PNG, with probe.json and frames.json beside them."""

from __future__ import annotations

import codecs
import dataclasses
import hashlib
import json
import math
import os
import shutil
import statistics
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import numpy.typing as npt
from PIL import Image

from services.core import child
from services.core.child import ChildGaveNoAnswer, ChildTimedOut, run_json_child
from services.core.errors import InvalidInput, NotAVideoError, StageError
from services.core.manifest import FrameSamplingParams

# Bytes read to recognise a container; MPEG-TS needs two 188-byte packets (M2TS: 192).
SNIFF_BYTES = 1024
# Sharpness is measured on grey frames reduced to at most this many pixels on the longest side,
# so the blur threshold means the same thing for a 720p and a 4K capture.
ANALYSIS_MAX_SIDE = 640
# A video whose frames stop before this share of its declared duration was cut short.
MIN_DECODED_COVERAGE = 0.9
PROGRESS_EVERY_FRAMES = 10
PNG_COMPRESS_LEVEL = 1

ProgressCallback = Callable[[int, int], None]

_HEIF_BRANDS = {b"heic", b"heix", b"heim", b"heis", b"hevc", b"hevx", b"mif1", b"msf1"}
_AVIF_BRANDS = {b"avif", b"avis"}
_LEGACY_QUICKTIME_ATOMS = {b"moov", b"mdat", b"wide"}
# A real MP4/MOV has a handful of top-level boxes (a fragmented one two per fragment); a file
# of millions of 8-byte boxes is refused after this many instead of being walked to the end.
MAX_TOP_LEVEL_BOXES = 100_000


@dataclass(frozen=True)
class VideoLimits:
    """What a probe accepts, read from the container headers before any frame is decoded:
    max_pixels per frame (width x height), max_duration_s in seconds, max_frames; and how an
    isolated probe (probe_video_isolated) is bounded: probe_timeout_s of wall time and
    probe_memory_bytes of address space for its process."""

    max_pixels: int = 4096 * 4096
    max_duration_s: float = 1800.0
    max_frames: int = 108_000
    probe_timeout_s: float = 30.0
    probe_memory_bytes: int = 1024**3

    def __post_init__(self) -> None:
        for name in ("max_pixels", "max_duration_s", "max_frames", "probe_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.probe_memory_bytes < 256 * 1024**2:
            raise ValueError("probe_memory_bytes must be at least 256 MiB (the decoder's imports)")


class VideoOverLimit(InvalidInput):
    """The video's headers declare more than a VideoLimits allows; `limit` names the setting
    (DREAM_MAX_VIDEO_PIXELS, ...) and `value` is what the file declares. Maps to HTTP 422."""

    def __init__(self, message: str, *, limit: str, value: float) -> None:
        super().__init__(
            message,
            errors=[{"path": "body.video", "message": message, "limit": limit, "value": value}],
        )
        self.limit, self.value = limit, value


# --- recognising what was uploaded -------------------------------------------------------------


def sniff_video_container(head: bytes) -> str | None:
    """The video container that `head` (the file's first bytes, ideally SNIFF_BYTES of them)
    starts like: "mp4", "mov", "matroska" (also WebM), "avi", "mpegts", "mpeg", "ogg", "flv";
    None when it is none of these (HEIF/AVIF still images are ISO-BMFF but return None)."""
    head = bytes(head)
    if head[4:8] == b"ftyp" and len(head) >= 12:
        brand = head[8:12]
        if brand in _HEIF_BRANDS or brand in _AVIF_BRANDS:
            return None
        return "mov" if brand == b"qt  " else "mp4"
    if head[4:8] in _LEGACY_QUICKTIME_ATOMS:
        return "mov"
    if head.startswith(b"\x1a\x45\xdf\xa3"):
        return "matroska"
    if head[:4] == b"RIFF" and head[8:12] == b"AVI ":
        return "avi"
    if len(head) > 188 and head[0] == 0x47 and head[188] == 0x47:
        return "mpegts"
    if len(head) > 196 and head[4] == 0x47 and head[196] == 0x47:
        return "mpegts"  # M2TS / AVCHD: 4-byte timecode before each 188-byte packet
    if head.startswith(b"\x00\x00\x01\xba"):
        return "mpeg"
    if head.startswith(b"OggS"):
        return "ogg"
    if head.startswith(b"FLV"):
        return "flv"
    return None


_SIGNATURES: tuple[tuple[bytes, str], ...] = (
    (b"\x89PNG\r\n\x1a\n", "PNG image"),
    (b"\xff\xd8\xff", "JPEG image"),
    (b"GIF87a", "GIF image"),
    (b"GIF89a", "GIF image"),
    (b"II*\x00", "TIFF image"),
    (b"MM\x00*", "TIFF image"),
    (b"%PDF", "PDF document"),
    (b"PK\x03\x04", "ZIP archive"),
    (b"PK\x05\x06", "ZIP archive"),
    (b"\x1f\x8b", "gzip data"),
    (b"BZh", "bzip2 data"),
    (b"\xfd7zXZ\x00", "xz data"),
    (b"7z\xbc\xaf\x27\x1c", "7-Zip archive"),
    (b"Rar!\x1a\x07", "RAR archive"),
    (b"\x7fELF", "ELF executable"),
    (b"ID3", "MP3 audio"),
    (b"fLaC", "FLAC audio"),
)
# Short signatures that ordinary text could also start with; tried after the text check.
_WEAK_SIGNATURES: tuple[tuple[bytes, str], ...] = (
    (b"BM", "BMP image"),
    (b"MZ", "Windows executable"),
)
_TEXT_PREVIEW_CHARS = 24


def describe_bytes(head: bytes) -> str:
    """A short human description of what a file starting with `head` holds, for error
    messages: "PNG image", "text (starts with 'hello')", "empty file", ..."""
    head = bytes(head)
    if not head:
        return "empty file"
    container = sniff_video_container(head)
    if container is not None:
        return f"{container} video container"
    if head[4:8] == b"ftyp":
        return "AVIF image" if head[8:12] in _AVIF_BRANDS else "HEIF image"
    if head[:4] == b"RIFF":
        kind = head[8:12]
        if kind == b"WAVE":
            return "WAV audio"
        if kind == b"WEBP":
            return "WebP image"
        return f"RIFF data ({kind.decode('latin-1')!r})"
    for magic, name in _SIGNATURES:
        if head.startswith(magic):
            return name
    text = _as_text(head)
    if text is not None:
        preview = " ".join(text.split())
        if not preview:
            return "text (whitespace only)"
        if len(preview) > _TEXT_PREVIEW_CHARS:
            preview = preview[:_TEXT_PREVIEW_CHARS] + "..."
        return f"text (starts with {preview!r})"
    for magic, name in _WEAK_SIGNATURES:
        if head.startswith(magic):
            return name
    if len(head) >= 2 and head[0] == 0xFF and head[1] & 0xE0 == 0xE0:
        return "MP3 audio"
    return f"unknown binary data (first bytes {head[:4].hex(' ')})"


def _as_text(head: bytes) -> str | None:
    """`head` decoded as UTF-8 when it reads as printable text (a multi-byte character cut
    at the end of the sample is forgiven), else None."""
    data = head.removeprefix(codecs.BOM_UTF8)
    if b"\x00" in data:
        return None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.reason != "unexpected end of data" or exc.start < len(data) - 3:
            return None
        text = data[: exc.start].decode("utf-8")
    if not text or not all(c.isprintable() or c in "\t\n\r\f\v" for c in text):
        return None
    return text


def _iso_bmff_damage(path: Path, size: int) -> str | None:
    """Why an MP4/MOV file is incomplete (a top-level box runs past the end of the file, or
    the 'moov' index never got written), or None when its top-level boxes are whole."""
    offset, boxes = 0, 0
    seen: set[bytes] = set()
    with path.open("rb") as f:
        while offset < size:
            boxes += 1
            if boxes > MAX_TOP_LEVEL_BOXES:
                return (
                    f"it has more than {MAX_TOP_LEVEL_BOXES} top-level boxes "
                    f"(stopped at byte {offset} of {size})"
                )
            f.seek(offset)
            header = f.read(16)
            if len(header) < 8:
                if not header.strip(b"\x00"):
                    break  # zero padding after the last box
                return f"the file ends inside a box header at byte {offset}"
            box_size = int.from_bytes(header[:4], "big")
            kind = header[4:8]
            if box_size == 1:  # 64-bit size follows the type
                if len(header) < 16:
                    return f"the file ends inside a box header at byte {offset}"
                box_size = int.from_bytes(header[8:16], "big")
            elif box_size == 0:  # box runs to the end of the file
                box_size = size - offset
            name = kind.decode("latin-1")
            if box_size < 8:
                return f"the {name!r} box at byte {offset} has an invalid size ({box_size})"
            if offset + box_size > size:
                return (
                    f"the {name!r} box at byte {offset} declares {box_size} bytes "
                    f"but only {size - offset} remain"
                )
            seen.add(kind)
            offset += box_size
    if b"moov" not in seen:
        return "it has no 'moov' index box (recording or upload did not finish)"
    return None


# --- probing -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class VideoProbe:
    """What the upload holds. duration_s in seconds, fps in frames per second, width/height
    in pixels of the decoded frames (rotation metadata is not applied), frame_count from the
    container index or, after sampling, the decoded count (None when unknown), size_bytes of
    the file."""

    container: str
    codec: str
    duration_s: float
    fps: float | None
    width: int
    height: int
    frame_count: int | None
    size_bytes: int

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class _Timeline:
    """A video stream's time span: start and span in seconds (exact), frames an estimate."""

    start: Fraction
    span: Fraction | None
    frames: int | None
    fps: Fraction | None


def probe_video(path: str | Path, limits: VideoLimits | None = None) -> VideoProbe:
    """Recognise the container, open it, check the frame size, duration and frame count its
    headers declare against `limits` (VideoLimits() when None), then decode its first frame.

    Raises VideoOverLimit naming the limit for a video over it, and NotAVideoError, saying
    what was found instead, for anything that is not a decodable video: another file type,
    audio only, no frames, truncated or corrupt. Runs in this process: for an untrusted file
    in a long-lived process use probe_video_isolated.
    """
    limits = limits or VideoLimits()
    path = Path(path)
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(SNIFF_BYTES)
    container_name = sniff_video_container(head)
    if container_name is None:
        raise NotAVideoError(f"not a video: found {describe_bytes(head)}")
    if container_name in ("mp4", "mov"):
        damage = _iso_bmff_damage(path, size)
        if damage is not None:
            raise NotAVideoError(
                f"the {container_name} file looks truncated or unfinished: {damage}"
            )
    try:
        with av.open(str(path)) as container:
            stream = _video_stream(container)
            # The stream parameters come from the container headers: no frame is decoded yet.
            _check_frame_size(stream.codec_context.width, stream.codec_context.height, limits)
            timeline = _read_timeline(container, stream, path)
            _check_timeline(timeline, limits)
            first = _first_frame(container, stream)
            _check_frame_size(first.width, first.height, limits)
            codec = stream.codec_context.name
    except av.FFmpegError as exc:
        raise NotAVideoError(
            f"the {container_name} file cannot be opened or decoded "
            f"(it may be truncated or corrupt): {exc}"
        ) from exc
    if timeline.span is not None:
        duration = timeline.span
    elif timeline.frames and timeline.fps:
        duration = timeline.frames / timeline.fps
    else:
        raise NotAVideoError("video has neither timestamps nor a frame rate")
    return VideoProbe(
        container=container_name,
        codec=codec,
        duration_s=float(duration),
        fps=float(timeline.fps) if timeline.fps else None,
        width=first.width,
        height=first.height,
        frame_count=timeline.frames,
        size_bytes=size,
    )


def _check_frame_size(width: int, height: int, limits: VideoLimits) -> None:
    """Refuse a frame of width x height pixels above limits.max_pixels (0 = not declared)."""
    pixels = int(width or 0) * int(height or 0)
    if pixels > limits.max_pixels:
        raise VideoOverLimit(
            f"video frames are {width}x{height} = {pixels} pixels, over the limit of "
            f"{limits.max_pixels} pixels (DREAM_MAX_VIDEO_PIXELS)",
            limit="DREAM_MAX_VIDEO_PIXELS",
            value=pixels,
        )


def _check_timeline(timeline: _Timeline, limits: VideoLimits) -> None:
    """Refuse a declared duration or frame count above the limits."""
    if timeline.span is not None and timeline.span > limits.max_duration_s:
        seconds = float(timeline.span)
        raise VideoOverLimit(
            f"video lasts {seconds:.1f} s, over the limit of {limits.max_duration_s:g} s "
            "(DREAM_MAX_VIDEO_DURATION_S)",
            limit="DREAM_MAX_VIDEO_DURATION_S",
            value=seconds,
        )
    if timeline.frames is not None and timeline.frames > limits.max_frames:
        raise VideoOverLimit(
            f"video has {timeline.frames} frames, over the limit of {limits.max_frames} "
            "(DREAM_MAX_VIDEO_FRAMES)",
            limit="DREAM_MAX_VIDEO_FRAMES",
            value=timeline.frames,
        )


_PROBE_CHILD = "from services.reconstruction.frames import _run_probe_child; _run_probe_child()"


def probe_video_isolated(path: str | Path, limits: VideoLimits | None = None) -> VideoProbe:
    """probe_video in a child process capped at limits.probe_memory_bytes of address space and
    limits.probe_timeout_s of wall time, so a hostile file costs one bounded process, never
    the caller. Raises as probe_video; a probe that runs out of time or memory is a
    NotAVideoError saying so."""
    limits = limits or VideoLimits()
    request = {"path": str(Path(path).resolve()), "limits": dataclasses.asdict(limits)}
    try:
        answer = run_json_child(_PROBE_CHILD, request, timeout_s=limits.probe_timeout_s)
    except ChildTimedOut:
        raise NotAVideoError(
            f"could not probe the video within {limits.probe_timeout_s:g} s (DREAM_PROBE_TIMEOUT_S)"
        ) from None
    except ChildGaveNoAnswer as exc:
        # Killed (the address-space cap makes allocations fail; a crash leaves no answer).
        raise NotAVideoError(
            f"could not probe the video within {limits.probe_memory_bytes} bytes of memory "
            f"(DREAM_PROBE_MEMORY_BYTES; probe exited with status {exc.returncode})"
        ) from None
    if "probe" in answer:
        return VideoProbe(**answer["probe"])
    if answer.get("limit"):
        raise VideoOverLimit(answer["message"], limit=answer["limit"], value=answer["value"])
    raise NotAVideoError(answer["message"])


def _run_probe_child() -> None:
    """The child side of probe_video_isolated: a JSON request on stdin, one JSON line out."""
    request = child.read_request()
    limits = VideoLimits(**request["limits"])
    cap = limits.probe_memory_bytes
    child.cap_address_space(cap)
    try:
        reply: dict[str, Any] = {"probe": probe_video(request["path"], limits).to_dict()}
    except VideoOverLimit as exc:
        reply = {"message": exc.message, "limit": exc.limit, "value": exc.value}
    except NotAVideoError as exc:
        reply = {"message": exc.message}
    except MemoryError:
        reply = {
            "message": f"could not probe the video within {cap} bytes of memory "
            "(DREAM_PROBE_MEMORY_BYTES)"
        }
    child.answer(reply)


def _video_stream(container: av.container.InputContainer) -> av.VideoStream:
    """The first real video stream (cover art in an audio file does not count)."""
    attached_pic = av.stream.Disposition.attached_pic
    for stream in container.streams.video:
        if not stream.disposition & attached_pic:
            return stream
    found = ", ".join(_describe_stream(s) for s in container.streams) or "no streams at all"
    raise NotAVideoError(f"no video stream (found: {found})")


def _describe_stream(stream: av.stream.Stream) -> str:
    context = getattr(stream, "codec_context", None)
    codec = context.name if context is not None else "unknown codec"
    if stream.type == "video" and stream.disposition & av.stream.Disposition.attached_pic:
        return f"cover image ({codec})"
    return f"{stream.type} ({codec})"


def _first_frame(container: av.container.InputContainer, stream: av.VideoStream) -> av.VideoFrame:
    for frame in container.decode(stream):
        return frame
    raise NotAVideoError("video stream has no decodable frames")


def _read_timeline(
    container: av.container.InputContainer, stream: av.VideoStream, path: Path
) -> _Timeline:
    """The stream's span from stream or container metadata; when neither has it, from the
    packet timestamps (a demux pass, no decoding)."""
    time_base = stream.time_base
    rate = stream.average_rate or stream.guessed_rate or stream.base_rate
    fps = Fraction(rate) if rate else None
    start: Fraction | None = None
    span: Fraction | None = None
    if time_base is not None and stream.start_time is not None:
        start = stream.start_time * time_base
    if time_base is not None and stream.duration:
        span = stream.duration * time_base
    elif container.duration:
        span = Fraction(container.duration, av.time_base)
        if start is None and container.start_time is not None:
            start = Fraction(container.start_time, av.time_base)
    frames = stream.frames or None
    if span is None:
        frames, first_pts, end_pts = _scan_packets(path, stream.index)
        if first_pts is not None and end_pts is not None and time_base is not None:
            start, span = first_pts * time_base, (end_pts - first_pts) * time_base
    if frames is None and span is not None and fps:
        frames = round(span * fps)
    if fps is None and frames and span:
        fps = frames / span
    return _Timeline(start=start or Fraction(0), span=span or None, frames=frames, fps=fps)


def _scan_packets(path: Path, stream_index: int) -> tuple[int, int | None, int | None]:
    """(packet count, first pts, end pts = last pts + its duration) of one stream, in the
    stream's time base; pts are None when the packets carry none."""
    count, first, end = 0, None, None
    with av.open(str(path)) as container:
        for packet in container.demux(container.streams[stream_index]):
            if packet.size == 0:
                continue  # the flush packet demux yields at the end
            count += 1
            if packet.pts is not None:
                first = packet.pts if first is None else min(first, packet.pts)
                packet_end = packet.pts + (packet.duration or 0)
                end = packet_end if end is None else max(end, packet_end)
    return count, first, end


# --- sharpness ---------------------------------------------------------------------------------


def laplacian_variance(gray: npt.NDArray[np.floating] | npt.NDArray[np.uint8]) -> float:
    """Variance of the 4-neighbour Laplacian of a 2-D (H, W) grey image: high when sharp,
    near zero when blurred or featureless. Units: grey levels squared."""
    g = np.asarray(gray, dtype=np.float64)
    if g.ndim != 2 or min(g.shape) < 3:
        raise ValueError(f"need a 2-D image of at least 3x3 pixels, got shape {g.shape}")
    lap = g[:-2, 1:-1] + g[2:, 1:-1] + g[1:-1, :-2] + g[1:-1, 2:] - 4.0 * g[1:-1, 1:-1]
    return float(lap.var())


def _analysis_gray(frame: av.VideoFrame) -> npt.NDArray[np.float64]:
    """The frame's luma as float64 (H', W'), block-averaged by a whole factor so the longest
    side is at most ANALYSIS_MAX_SIDE."""
    gray = frame.to_ndarray(format="gray")
    factor = -(-max(gray.shape) // ANALYSIS_MAX_SIDE)
    if factor == 1:
        return gray.astype(np.float64)
    h, w = (gray.shape[0] // factor) * factor, (gray.shape[1] // factor) * factor
    blocks = gray[:h, :w].reshape(h // factor, factor, w // factor, factor)
    # Exact integer sums first: faster than a float mean and bit-identical everywhere.
    sums = blocks.sum(axis=3, dtype=np.uint32).sum(axis=1, dtype=np.uint32)
    return sums.astype(np.float64) / (factor * factor)


# --- sampling ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameRecord:
    """One kept frame: file name in out_dir, index k in time order, the decoded frame it came
    from, its time in seconds since the stream start (None without timestamps), sharpness
    (Laplacian variance), written size in pixels, sha256 of the written image's raw RGB8."""

    file: str
    index: int
    source_frame_index: int
    timestamp_s: float | None
    sharpness: float
    width: int
    height: int
    sha256: str


def frame_times(frames: Sequence[FrameRecord] | Sequence[dict]) -> dict[str, float] | None:
    """Frame file -> seconds since the stream start, for SfM's rolling-shutter refinement
    (records as FrameRecord or as frames.json's dicts); None when a frame has no timestamp."""
    times = {}
    for frame in frames:
        record = frame if isinstance(frame, dict) else dataclasses.asdict(frame)
        if record.get("timestamp_s") is None:
            return None
        times[record["file"]] = float(record["timestamp_s"])
    return times


@dataclass(frozen=True)
class FrameSamplingReport:
    """What sample_frames kept and why: windows is the number of time windows, empty_windows
    those no frame fell in, rejected_blurry the source frame indices of windows judged blurry."""

    frames: list[FrameRecord]
    decoded_frames: int
    windows: int
    empty_windows: int
    rejected_blurry: list[int]
    median_sharpness: float
    params: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class _Candidate:
    """A window's best decoded frame so far; only one is held per open window."""

    frame: av.VideoFrame
    source_index: int
    time: Fraction | None
    sharpness: float


@dataclass(frozen=True)
class _Staged:
    """A window's winner, already written to the staging folder."""

    path: Path
    source_index: int
    timestamp_s: float | None
    sharpness: float
    width: int
    height: int
    sha256: str


def sample_frames(
    video_path: str | Path,
    out_dir: str | Path,
    params: FrameSamplingParams,
    progress: ProgressCallback | None = None,
) -> FrameSamplingReport:
    """Keep the sharpest frame of each of `params.frame_count` equal time windows, drop
    windows whose winner is below `params.blur_ratio` x the median winner sharpness (and
    featureless ones), and write the rest as out_dir/frame_0000.png... in time order,
    downscaled to `params.max_side` pixels on the longest side. Earlier frame_*.png files in
    out_dir are removed.

    Decodes the video once, holding one candidate frame per open window. progress, if given,
    is called with (frames decoded, estimated total) every PROGRESS_EVERY_FRAMES frames.
    Raises NotAVideoError when the video cannot be decoded or was cut short, StageError when
    fewer than two sharp frames remain.
    """
    if not isinstance(params, FrameSamplingParams):
        raise TypeError(f"params must be FrameSamplingParams, got {type(params).__name__}")
    video_path, out_dir = Path(video_path), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob("frame_*.png"):
        stale.unlink()
    staging = Path(tempfile.mkdtemp(prefix=".frames-", dir=out_dir))
    try:
        staged, decoded = _stage_window_winners(video_path, staging, params, progress)
        return _keep_sharp(staged, decoded, out_dir, params)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _stage_window_winners(
    video_path: Path,
    staging: Path,
    params: FrameSamplingParams,
    progress: ProgressCallback | None,
) -> tuple[dict[int, _Staged], int]:
    """Decode every frame once; write each window's sharpest frame into staging. Returns the
    winners by window and the number of decoded frames."""
    windows = params.frame_count
    open_windows: dict[int, _Candidate] = {}
    staged: dict[int, _Staged] = {}
    decoded = 0
    latest: Fraction | None = None
    try:
        with av.open(str(video_path)) as container:
            stream = _video_stream(container)
            stream.thread_type = "AUTO"  # frame threading; output is the same frames in order
            timeline = _read_timeline(container, stream, video_path)
            estimate = timeline.frames or 0
            for frame in container.decode(stream):
                index = decoded
                decoded += 1
                time = None
                if frame.pts is not None and stream.time_base is not None:
                    time = frame.pts * stream.time_base - timeline.start
                    latest = time if latest is None else max(latest, time)
                window = _window_of(time, index, timeline, windows)
                sharpness = laplacian_variance(_analysis_gray(frame))
                # Frames come in presentation order, so earlier windows are complete.
                for done in sorted(w for w in open_windows if w < window):
                    staged[done] = _stage(open_windows.pop(done), staging, done, params.max_side)
                if window in staged:  # an out-of-order frame for a finished window
                    if sharpness > staged[window].sharpness:
                        late = _Candidate(frame, index, time, sharpness)
                        staged[window] = _stage(late, staging, window, params.max_side)
                elif window not in open_windows or sharpness > open_windows[window].sharpness:
                    open_windows[window] = _Candidate(frame, index, time, sharpness)
                if progress is not None and decoded % PROGRESS_EVERY_FRAMES == 0:
                    progress(decoded, max(estimate, decoded))
            for done in sorted(open_windows):
                staged[done] = _stage(open_windows.pop(done), staging, done, params.max_side)
    except av.FFmpegError as exc:
        where = "cannot be opened" if decoded == 0 else f"stopped decoding after {decoded} frames"
        raise NotAVideoError(f"video {where} (it may be truncated or corrupt): {exc}") from exc
    if progress is not None:
        progress(decoded, decoded)
    if decoded == 0:
        raise NotAVideoError("video stream has no decodable frames")
    _check_not_cut_short(latest, timeline)
    return staged, decoded


def _window_of(time: Fraction | None, index: int, timeline: _Timeline, windows: int) -> int:
    """Which of `windows` equal windows a frame falls in: by its time (seconds since the
    stream start) when known, else by its index among the estimated frames."""
    if time is not None and timeline.span:
        window = math.floor(time * windows / timeline.span)
    elif timeline.frames:
        window = index * windows // timeline.frames
    else:
        window = 0
    return min(max(window, 0), windows - 1)


def _check_not_cut_short(latest: Fraction | None, timeline: _Timeline) -> None:
    """Raise NotAVideoError when decoded frames stop well before the declared duration (a
    truncated Matroska or MP4 upload still carries its full duration in the header)."""
    if latest is None or not timeline.span:
        return
    frame_time = 1 / timeline.fps if timeline.fps else Fraction(0)
    covered = (latest + frame_time) / timeline.span
    if covered < MIN_DECODED_COVERAGE:
        raise NotAVideoError(
            f"video looks truncated: frames stop at {float(latest + frame_time):.2f} s "
            f"of the declared {float(timeline.span):.2f} s"
        )


def _stage(candidate: _Candidate, staging: Path, window: int, max_side: int) -> _Staged:
    """Write a window's winner as PNG (downscaled with LANCZOS when its longest side exceeds
    max_side pixels) and hash the RGB8 pixels actually written."""
    image = Image.fromarray(candidate.frame.to_ndarray(format="rgb24"))
    width, height = image.size
    if max(width, height) > max_side:
        if width >= height:
            size = (max_side, max(1, round(height * max_side / width)))
        else:
            size = (max(1, round(width * max_side / height)), max_side)
        image = image.resize(size, Image.Resampling.LANCZOS)
    path = staging / f"window_{window:04d}.png"
    # Level 1: these are intermediate files; level 6 costs ~3x the time for a few percent.
    image.save(path, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    return _Staged(
        path=path,
        source_index=candidate.source_index,
        timestamp_s=float(candidate.time) if candidate.time is not None else None,
        sharpness=candidate.sharpness,
        width=image.width,
        height=image.height,
        sha256=hashlib.sha256(image.tobytes()).hexdigest(),
    )


def _keep_sharp(
    staged: dict[int, _Staged], decoded: int, out_dir: Path, params: FrameSamplingParams
) -> FrameSamplingReport:
    """Reject blurry winners against the median and move the rest to frame_{k:04d}.png."""
    winners = [staged[w] for w in sorted(staged)]
    median = statistics.median(s.sharpness for s in winners)
    threshold = params.blur_ratio * median
    # A featureless frame (zero Laplacian) is useless even when every window is featureless.
    sharp = [s.sharpness >= threshold and s.sharpness > 0.0 for s in winners]
    kept = [s for s, ok in zip(winners, sharp, strict=True) if ok]
    rejected = [s.source_index for s, ok in zip(winners, sharp, strict=True) if not ok]
    if len(kept) < 2:
        raise StageError(
            f"only {len(kept)} sharp frame(s) out of {len(winners)} windows "
            f"({decoded} frames decoded, blur_ratio {params.blur_ratio}); "
            "the capture is too short, too blurry or featureless"
        )
    records = []
    for k, s in enumerate(kept):
        name = f"frame_{k:04d}.png"
        os.replace(s.path, out_dir / name)
        records.append(
            FrameRecord(
                file=name,
                index=k,
                source_frame_index=s.source_index,
                timestamp_s=s.timestamp_s,
                sharpness=s.sharpness,
                width=s.width,
                height=s.height,
                sha256=s.sha256,
            )
        )
    return FrameSamplingReport(
        frames=records,
        decoded_frames=decoded,
        windows=params.frame_count,
        empty_windows=params.frame_count - len(winners),
        rejected_blurry=rejected,
        median_sharpness=median,
        params=dataclasses.asdict(params),
    )


# --- the stage ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class IngestResult:
    """The ingest stage's output: the probe (frame_count = frames decoded) and the report."""

    probe: VideoProbe
    report: FrameSamplingReport

    def to_dict(self) -> dict[str, Any]:
        return {"probe": self.probe.to_dict(), "report": self.report.to_dict()}

    @property
    def metrics(self) -> dict[str, Any]:
        """The stage's headline numbers: the probe, frames kept, decoded and rejected."""
        return {
            "probe": self.probe.to_dict(),
            "frames_kept": len(self.report.frames),
            "frames_decoded": self.report.decoded_frames,
            "rejected_blurry": len(self.report.rejected_blurry),
        }


def ingest_video(
    video_path: str | Path,
    out_dir: str | Path,
    params: FrameSamplingParams,
    progress: ProgressCallback | None = None,
) -> IngestResult:
    """Probe the video, sample its sharp frames into out_dir, and write probe.json and
    frames.json (the sampling report) beside them. Raises as probe_video and sample_frames."""
    probe = probe_video(video_path)
    report = sample_frames(video_path, out_dir, params, progress=progress)
    probe = dataclasses.replace(probe, frame_count=report.decoded_frames)
    out_dir = Path(out_dir)
    _write_json(out_dir / "probe.json", probe.to_dict())
    _write_json(out_dir / "frames.json", report.to_dict())
    return IngestResult(probe=probe, report=report)


def run_ingest(
    video_path: str | Path,
    out_dir: str | Path,
    params: FrameSamplingParams,
    progress: ProgressCallback | None = None,
) -> IngestResult:
    """The ingest stage on local files (the worker adapter and `dream reconstruct` both call
    it): out_dir/frames/ (the sampled frames) with out_dir/probe.json and out_dir/frames.json
    beside it. Raises as ingest_video."""
    out_dir = Path(out_dir)
    frames = out_dir / "frames"
    frames.mkdir(parents=True, exist_ok=True)
    result = ingest_video(video_path, frames, params, progress=progress)
    # Reports live beside the frames directory, not inside it.
    for name in ("probe.json", "frames.json"):
        (frames / name).replace(out_dir / name)
    return result


def _write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")
