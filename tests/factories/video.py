"""Synthetic media for tests: a seeded workspace-like video with a smoothly moving camera,
audio-only files, a video stream without frames, truncated copies of any file, and hostile
files that are small on disk but declare huge work (box bomb, resolution bomb, PNG bomb)."""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
from PIL import Image, ImageFilter

_CONTAINER_BY_SUFFIX = {".mkv": "matroska", ".webm": "webm", ".mov": "mov", ".avi": "avi"}


def default_video_codec() -> str:
    """The H.264 encoder when this PyAV build has it (what phones record), else MPEG-4 Part 2."""
    return "libx264" if "libx264" in av.codecs_available else "mpeg4"


def _workspace_texture(rng: np.random.Generator, width: int, height: int) -> Image.Image:
    """A high-contrast 'table top': 8 px grey noise blocks plus outlined coloured boxes."""
    blocks = rng.integers(30, 226, size=(height // 8 + 1, width // 8 + 1), dtype=np.uint8)
    grey = np.repeat(np.repeat(blocks, 8, axis=0), 8, axis=1)[:height, :width]
    rgb = np.stack([grey, grey, grey], axis=-1)
    for _ in range(40):
        w, h = (int(v) for v in rng.integers(12, max(13, width // 6), size=2))
        x, y = int(rng.integers(0, width - w)), int(rng.integers(0, height - h))
        rgb[y : y + h, x : x + w] = 0  # dark outline
        rgb[y + 2 : y + h - 2, x + 2 : x + w - 2] = rng.integers(0, 256, size=3, dtype=np.uint8)
    return Image.fromarray(rgb)


def make_video(
    path: str | Path,
    *,
    frames: int = 60,
    size: tuple[int, int] = (320, 240),
    fps: int = 30,
    seed: int = 0,
    blur_frames: Iterable[int] = (),
    codec: str | None = None,
    faststart: bool = False,
) -> Path:
    """Write a deterministic video (yuv420p) of a camera panning and zooming over a seeded
    texture; frames whose index is in `blur_frames` are heavily box-blurred.

    The container follows the suffix (.mp4 unless .mkv/.webm/.mov/.avi); size is (width,
    height) in pixels, both even; fps in frames per second. faststart puts an MP4's 'moov'
    index before the media data (as streaming uploads usually do).
    """
    width, height = size
    path = Path(path)
    blurred = set(blur_frames)
    rng = np.random.default_rng(seed)
    texture = _workspace_texture(rng, 2 * width, 2 * height)
    codec = codec or default_video_codec()
    container_format = _CONTAINER_BY_SUFFIX.get(path.suffix.lower(), "mp4")
    container_options = {"movflags": "+faststart"} if faststart else {}
    with av.open(
        str(path), "w", format=container_format, container_options=container_options
    ) as out:
        stream = out.add_stream(codec, rate=Fraction(fps))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        if codec == "libx264":
            stream.options = {"preset": "veryfast", "crf": "18"}
        for i in range(frames):
            t = i / (frames - 1) if frames > 1 else 0.0
            ease = 0.5 - 0.5 * math.cos(math.pi * t)
            scale = 1.2 * (1.0 - 0.2 * ease)  # zoom in by a fifth over the clip
            cx = (0.35 + 0.3 * ease) * 2 * width
            cy = (0.40 + 0.2 * ease) * 2 * height
            half_w, half_h = scale * width / 2, scale * height / 2
            box = (cx - half_w, cy - half_h, cx + half_w, cy + half_h)
            image = texture.transform(
                (width, height), Image.Transform.EXTENT, box, Image.Resampling.BILINEAR
            )
            if i in blurred:
                image = image.filter(ImageFilter.BoxBlur(max(4, width // 40)))
            frame = av.VideoFrame.from_ndarray(np.asarray(image), format="rgb24")
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return path


def make_audio(path: str | Path, *, seconds: float = 0.5, sample_rate: int = 16000) -> Path:
    """Write an audio-only file holding a 440 Hz tone: .wav (PCM), .m4a (AAC in an MP4
    container) or .ogg (FLAC in Ogg), chosen by the suffix."""
    path = Path(path)
    codec, container_format = {
        ".wav": ("pcm_s16le", "wav"),
        ".m4a": ("aac", "mp4"),
        ".ogg": ("flac", "ogg"),
    }[path.suffix]
    n = int(seconds * sample_rate)
    tone = (0.3 * np.sin(2 * math.pi * 440 * np.arange(n) / sample_rate) * 32767).astype(np.int16)
    with av.open(str(path), "w", format=container_format) as out:
        stream = out.add_stream(codec, rate=sample_rate, layout="mono")
        chunk = 1024
        for start in range(0, n, chunk):
            frame = av.AudioFrame.from_ndarray(
                tone[None, start : start + chunk], format="s16", layout="mono"
            )
            frame.sample_rate = sample_rate
            frame.pts = start
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return path


def make_frameless_video(path: str | Path, *, size: tuple[int, int] = (64, 48)) -> Path:
    """Write an .avi whose video stream is declared but holds no frames (an empty .mp4 would
    lose the stream altogether on reading)."""
    path = Path(path)
    with av.open(str(path), "w", format="avi") as out:
        stream = out.add_stream("mpeg4", rate=30)
        stream.width, stream.height, stream.pix_fmt = size[0], size[1], "yuv420p"
        out.start_encoding()  # PyAV writes the header lazily, on the first packet
    return path


def truncate_file(src: str | Path, dst: str | Path, fraction: float) -> Path:
    """Copy the first `fraction` (0..1) of src's bytes to dst, like an interrupted upload."""
    data = Path(src).read_bytes()
    dst = Path(dst)
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def make_box_bomb(path: str | Path, *, boxes: int = 100_001) -> Path:
    """Write an MP4 of an 'ftyp' box followed by `boxes` empty 8-byte 'free' boxes (800 KB for
    the default): a top-level box walk without a cap loops once per box."""
    path = Path(path)
    ftyp = struct.pack(">I4s4sI4s4s", 24, b"ftyp", b"isom", 512, b"isom", b"mp41")
    path.write_bytes(ftyp + struct.pack(">I4s", 8, b"free") * boxes)
    return path


def make_resolution_bomb(path: str | Path, *, size: tuple[int, int] = (16000, 16000)) -> Path:
    """Write a 6 KB AVI of two 16x16 raw frames whose headers (avih and the stream's
    BITMAPINFOHEADER) declare `size` (width, height) in pixels: what a decoder would
    allocate per frame if it believed them."""
    path = Path(path)
    with av.open(str(path), "w", format="avi") as out:
        stream = out.add_stream("rawvideo", rate=30)
        stream.width, stream.height, stream.pix_fmt = 16, 16, "yuv420p"
        for shade in (90, 160):
            rgb = np.full((16, 16, 3), shade, dtype=np.uint8)
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format="yuv420p")
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    data = bytearray(path.read_bytes())
    avih = data.index(b"avih") + 8 + 32  # dwWidth, dwHeight after eight other DWORDs
    strf = data.index(b"strf") + 8 + 4  # biWidth, biHeight after biSize
    data[avih : avih + 8] = struct.pack("<II", *size)
    data[strf : strf + 8] = struct.pack("<ii", *size)
    path.write_bytes(bytes(data))
    return path


def png_bomb_bytes(size: tuple[int, int] = (100_000, 100_000)) -> bytes:
    """A valid-looking PNG (signature, IHDR with a correct CRC, a tiny IDAT, IEND) whose
    header declares `size` (width, height) in pixels: 10 gigapixels by default, in 60 bytes."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    ihdr = struct.pack(">IIBBBBB", size[0], size[1], 8, 2, 0, 0, 0)  # 8-bit RGB
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\x00" * 64))
        + chunk(b"IEND", b"")
    )
