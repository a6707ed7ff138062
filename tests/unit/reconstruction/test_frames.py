"""Unit tests of the ingest stage logic (services/reconstruction/frames.py) on synthetic
videos from tests/factories/video.py."""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from services.core.errors import NotAVideoError, StageError
from services.core.manifest import FrameSamplingParams
from services.reconstruction.frames import (
    MAX_TOP_LEVEL_BOXES,
    SNIFF_BYTES,
    VideoLimits,
    VideoOverLimit,
    describe_bytes,
    ingest_video,
    laplacian_variance,
    probe_video,
    probe_video_isolated,
    sample_frames,
    sniff_video_container,
)
from tests.factories.video import (
    default_video_codec,
    make_audio,
    make_box_bomb,
    make_frameless_video,
    make_resolution_bomb,
    make_video,
    truncate_file,
)

BLURRED_WINDOW = range(20, 30)  # with 60 frames and 6 windows: exactly window 2


@pytest.fixture(scope="module")
def media(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("media")


@pytest.fixture(scope="module")
def clip(media: Path) -> Path:
    return make_video(media / "clip.mp4")


@pytest.fixture(scope="module")
def blurred_clip(media: Path) -> Path:
    return make_video(media / "blurred.mp4", blur_frames=BLURRED_WINDOW)


def _png_bytes(size: tuple[int, int] = (8, 8)) -> bytes:
    buffer = io.BytesIO()
    Image.new("RGB", size, (200, 10, 10)).save(buffer, format="PNG")
    return buffer.getvalue()


def _head(path: Path) -> bytes:
    return path.read_bytes()[:SNIFF_BYTES]


# --- sniffing and describing -------------------------------------------------------------------


def test_sniff_recognises_generated_containers(media: Path, clip: Path) -> None:
    webm = make_video(media / "sniff.webm", frames=4, size=(64, 48), codec="libvpx-vp9")
    mov = make_video(media / "sniff.mov", frames=4, size=(64, 48))
    avi = make_video(media / "sniff.avi", frames=4, size=(64, 48), codec="mpeg4")
    assert sniff_video_container(_head(clip)) == "mp4"
    assert sniff_video_container(_head(webm)) == "matroska"
    assert sniff_video_container(_head(mov)) == "mov"
    assert sniff_video_container(_head(avi)) == "avi"


@pytest.mark.parametrize(
    ("head", "expected"),
    [
        (b"\x00\x00\x00\x14ftypqt  \x00\x00\x00\x00", "mov"),
        (b"\x00\x00\x00\x18ftypmp42\x00\x00\x00\x00", "mp4"),
        (b"\x1a\x45\xdf\xa3\x9f\x42\x86\x81", "matroska"),
        (b"RIFF\x00\x00\x00\x00AVI LIST", "avi"),
        (b"\x47" + bytes(187) + b"\x47" + bytes(10), "mpegts"),
        (b"\x00\x00\x01\xba\x44\x00", "mpeg"),
        (b"OggS\x00\x02", "ogg"),
        (b"FLV\x01\x05", "flv"),
        (b"\x00\x00\x00\x18ftypheic\x00\x00\x00\x00", None),  # HEIF still image
        (b"RIFF\x00\x00\x00\x00WAVEfmt ", None),
        (b"\x47" + bytes(20), None),  # one sync byte is not a transport stream
        (_png_bytes(), None),
        (b"", None),
    ],
)
def test_sniff_by_magic_bytes(head: bytes, expected: str | None) -> None:
    assert sniff_video_container(head) == expected


def _zip_bytes() -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("a.txt", "x")
    return buffer.getvalue()


@pytest.mark.parametrize(
    ("head", "expected"),
    [
        (_png_bytes(), "PNG image"),
        (b"\xff\xd8\xff\xe0\x00\x10JFIF", "JPEG image"),
        (b"%PDF-1.7\n%\xe2\xe3", "PDF document"),
        (_zip_bytes(), "ZIP archive"),
        (gzip.compress(b"payload", mtime=0), "gzip data"),
        (b"RIFF\x00\x00\x00\x00WAVEfmt ", "WAV audio"),
        (b"\x00\x00\x00\x18ftypheic\x00\x00\x00\x00", "HEIF image"),
        (b"hello", "text (starts with 'hello')"),
        (b"  hello\n  world  ", "text (starts with 'hello world')"),
        ("caf\u00e9".encode()[:-1], "text (starts with 'caf')"),  # cut mid-character
        (b"", "empty file"),
        (b"\x00\x11\x22\x33\x99\xaa", "unknown binary data (first bytes 00 11 22 33)"),
    ],
)
def test_describe_bytes(head: bytes, expected: str) -> None:
    assert describe_bytes(head) == expected


def test_describe_bytes_shortens_long_text() -> None:
    description = describe_bytes(b"x" * 500)
    assert description.startswith("text (starts with 'xxxx")
    assert len(description) < 60


# --- probing -----------------------------------------------------------------------------------


def test_probe_reports_stream_properties(clip: Path) -> None:
    probe = probe_video(clip)
    assert probe.container == "mp4"
    assert probe.codec == ("h264" if default_video_codec() == "libx264" else "mpeg4")
    assert (probe.width, probe.height) == (320, 240)
    assert probe.fps == pytest.approx(30.0)
    assert probe.duration_s == pytest.approx(2.0, abs=0.05)
    assert probe.frame_count == 60
    assert probe.size_bytes == clip.stat().st_size
    assert probe.to_dict()["width"] == 320


def test_probe_portrait_matroska(media: Path) -> None:
    path = make_video(media / "portrait.mkv", frames=15, size=(96, 160), fps=15)
    probe = probe_video(path)
    assert probe.container == "matroska"
    assert (probe.width, probe.height) == (96, 160)
    assert probe.duration_s == pytest.approx(1.0, abs=0.1)


def test_probe_rejects_png(media: Path) -> None:
    path = media / "photo.mp4"  # the name lies; the bytes decide
    path.write_bytes(_png_bytes())
    with pytest.raises(NotAVideoError, match=r"not a video: found PNG image"):
        probe_video(path)


def test_probe_rejects_text(media: Path) -> None:
    path = media / "notes.mp4"
    path.write_text("hello, this is not a video\n")
    with pytest.raises(NotAVideoError, match=r"found text \(starts with 'hello, this"):
        probe_video(path)


def test_probe_rejects_empty_file(media: Path) -> None:
    path = media / "empty.mp4"
    path.write_bytes(b"")
    with pytest.raises(NotAVideoError, match="found empty file"):
        probe_video(path)


@pytest.mark.parametrize("faststart", [False, True], ids=["moov-at-end", "moov-first"])
def test_probe_rejects_truncated_mp4(media: Path, faststart: bool) -> None:
    whole = make_video(media / f"whole-{faststart}.mp4", faststart=faststart)
    cut = truncate_file(whole, media / f"cut-{faststart}.mp4", 0.3)
    with pytest.raises(NotAVideoError, match="looks truncated") as raised:
        probe_video(cut)
    assert "box" in str(raised.value)
    # Sampling without probing first must also fail with our error, never av's.
    with pytest.raises(NotAVideoError, match="truncated"):
        sample_frames(cut, media / f"cut-{faststart}-out", FrameSamplingParams(frame_count=6))


def test_truncated_matroska_is_caught_while_sampling(media: Path) -> None:
    whole = make_video(media / "whole.mkv")
    cut = truncate_file(whole, media / "cut.mkv", 0.3)
    with pytest.raises(NotAVideoError, match=r"video looks truncated: frames stop at"):
        ingest_video(cut, media / "cut-mkv-out", FrameSamplingParams(frame_count=6))


def test_probe_wraps_decoder_errors(media: Path) -> None:
    # A Matroska signature followed by noise: only the demuxer can tell.
    path = media / "garbage.mkv"
    path.write_bytes(b"\x1a\x45\xdf\xa3" + np.random.default_rng(0).bytes(2000))
    with pytest.raises(NotAVideoError, match=r"cannot be opened or decoded .*Invalid data"):
        probe_video(path)


@pytest.mark.parametrize(
    ("suffix", "message"),
    [
        (".wav", r"not a video: found WAV audio"),
        (".m4a", r"no video stream \(found: audio \(aac\)\)"),
        (".ogg", r"no video stream \(found: audio \(flac\)\)"),
    ],
)
def test_probe_rejects_audio_only(media: Path, suffix: str, message: str) -> None:
    path = make_audio(media / f"voice{suffix}")
    with pytest.raises(NotAVideoError, match=message):
        probe_video(path)


def test_probe_rejects_frameless_video_stream(media: Path) -> None:
    path = make_frameless_video(media / "frameless.avi")
    with pytest.raises(NotAVideoError, match="video stream has no decodable frames"):
        probe_video(path)


# --- sharpness and sampling --------------------------------------------------------------------


def test_laplacian_variance_separates_sharp_from_blurred() -> None:
    rng = np.random.default_rng(0)
    sharp = rng.integers(0, 256, size=(64, 64)).astype(np.float64)
    blurred = (sharp + np.roll(sharp, 1, 0) + np.roll(sharp, 1, 1) + np.roll(sharp, 1, (0, 1))) / 4
    assert laplacian_variance(np.full((10, 10), 7.0)) == 0.0
    assert laplacian_variance(blurred) < 0.5 * laplacian_variance(sharp)
    with pytest.raises(ValueError, match="2-D"):
        laplacian_variance(np.zeros((4, 4, 3)))


def test_sample_rejects_the_blurred_window(blurred_clip: Path, tmp_path: Path) -> None:
    report = sample_frames(blurred_clip, tmp_path, FrameSamplingParams(frame_count=6))
    assert report.decoded_frames == 60
    assert report.windows == 6
    assert len(report.rejected_blurry) == 1
    assert report.rejected_blurry[0] in BLURRED_WINDOW
    sources = [f.source_frame_index for f in report.frames]
    assert len(sources) == 5
    assert not set(sources) & set(BLURRED_WINDOW)
    # One frame per remaining window, in time order.
    assert [s // 10 for s in sources] == [0, 1, 3, 4, 5]
    assert [f.index for f in report.frames] == list(range(5))
    timestamps = [f.timestamp_s for f in report.frames]
    assert timestamps == sorted(timestamps)
    assert timestamps[0] == pytest.approx(sources[0] / 30)


def test_sample_picks_the_sharp_frame_inside_each_window(media: Path, tmp_path: Path) -> None:
    sharp = {3, 13, 23, 33, 43, 53}
    path = make_video(media / "mostly-blurred.mp4", blur_frames=set(range(60)) - sharp)
    report = sample_frames(path, tmp_path, FrameSamplingParams(frame_count=6))
    assert [f.source_frame_index for f in report.frames] == sorted(sharp)
    assert report.rejected_blurry == []


def test_sample_keeps_at_most_frame_count(clip: Path, tmp_path: Path) -> None:
    report = sample_frames(clip, tmp_path, FrameSamplingParams(frame_count=8, blur_ratio=0.0))
    assert 2 <= len(report.frames) <= 8
    assert report.empty_windows == 0


def test_written_pngs_match_the_report(blurred_clip: Path, tmp_path: Path) -> None:
    (tmp_path / "frame_0099.png").write_bytes(b"stale")
    report = sample_frames(blurred_clip, tmp_path, FrameSamplingParams(frame_count=6))
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [f"frame_{k:04d}.png" for k in range(len(report.frames))]
    for record in report.frames:
        with Image.open(tmp_path / record.file) as image:
            assert image.format == "PNG"
            rgb = np.asarray(image.convert("RGB"))
        assert rgb.shape == (record.height, record.width, 3)
        assert hashlib.sha256(rgb.tobytes()).hexdigest() == record.sha256


def test_sampling_is_deterministic(blurred_clip: Path, tmp_path: Path) -> None:
    params = FrameSamplingParams(frame_count=6)
    first = sample_frames(blurred_clip, tmp_path / "a", params)
    second = sample_frames(blurred_clip, tmp_path / "b", params)
    assert first.to_dict() == second.to_dict()
    for record in first.frames:
        assert (tmp_path / "a" / record.file).read_bytes() == (
            tmp_path / "b" / record.file
        ).read_bytes()


@pytest.mark.parametrize(("size", "expected"), [((320, 240), (160, 120)), ((240, 320), (120, 160))])
def test_max_side_downscales(
    media: Path, tmp_path: Path, size: tuple[int, int], expected: tuple[int, int]
) -> None:
    path = make_video(media / f"downscale-{size[0]}x{size[1]}.mp4", frames=20, size=size)
    report = sample_frames(path, tmp_path, FrameSamplingParams(frame_count=4, max_side=160))
    assert report.frames
    for record in report.frames:
        assert (record.width, record.height) == expected
        with Image.open(tmp_path / record.file) as image:
            assert image.size == expected


def test_frames_smaller_than_max_side_keep_their_size(clip: Path, tmp_path: Path) -> None:
    report = sample_frames(clip, tmp_path, FrameSamplingParams(frame_count=4, max_side=320))
    assert {(f.width, f.height) for f in report.frames} == {(320, 240)}


def test_too_few_frames_is_a_stage_error(media: Path, tmp_path: Path) -> None:
    path = make_video(media / "single.mp4", frames=1)
    with pytest.raises(StageError, match=r"only 1 sharp frame"):
        sample_frames(path, tmp_path, FrameSamplingParams(frame_count=6))


def test_progress_is_reported(clip: Path, tmp_path: Path) -> None:
    calls: list[tuple[int, int]] = []
    params = FrameSamplingParams(frame_count=6)
    sample_frames(clip, tmp_path, params, progress=lambda done, total: calls.append((done, total)))
    assert calls[0] == (10, 60)
    assert calls[-1] == (60, 60)
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)


def test_ingest_writes_probe_and_report(blurred_clip: Path, tmp_path: Path) -> None:
    result = ingest_video(blurred_clip, tmp_path, FrameSamplingParams(frame_count=6))
    assert result.probe.frame_count == 60
    assert json.loads((tmp_path / "probe.json").read_text()) == result.probe.to_dict()
    assert json.loads((tmp_path / "frames.json").read_text()) == result.report.to_dict()
    assert result.to_dict()["report"]["params"] == {
        "frame_count": 6,
        "blur_ratio": 0.3,
        "max_side": 1600,
    }


# --- hostile files: limits from the headers, a capped box walk, a bounded child process -------


def test_box_bomb_is_refused_after_the_box_cap(tmp_path: Path) -> None:
    bomb = make_box_bomb(tmp_path / "boxes.mp4", boxes=MAX_TOP_LEVEL_BOXES + 1)
    with pytest.raises(NotAVideoError, match=f"more than {MAX_TOP_LEVEL_BOXES} top-level boxes"):
        probe_video(bomb)


def test_resolution_bomb_is_refused_from_its_headers(tmp_path: Path) -> None:
    bomb = make_resolution_bomb(tmp_path / "huge.avi", size=(16000, 16000))
    with pytest.raises(VideoOverLimit, match="16000x16000 = 256000000 pixels") as caught:
        probe_video(bomb)
    assert caught.value.limit == "DREAM_MAX_VIDEO_PIXELS"
    assert caught.value.value == 256_000_000


@pytest.mark.parametrize(
    ("limits", "setting"),
    [
        (VideoLimits(max_pixels=320 * 240 - 1), "DREAM_MAX_VIDEO_PIXELS"),
        (VideoLimits(max_duration_s=1.0), "DREAM_MAX_VIDEO_DURATION_S"),
        (VideoLimits(max_frames=59), "DREAM_MAX_VIDEO_FRAMES"),
    ],
)
def test_each_header_limit_is_enforced(clip: Path, limits: VideoLimits, setting: str) -> None:
    with pytest.raises(VideoOverLimit, match=setting) as caught:
        probe_video(clip, limits)
    assert caught.value.limit == setting


def test_limits_at_the_clip_pass(clip: Path) -> None:
    limits = VideoLimits(max_pixels=320 * 240, max_duration_s=2.0, max_frames=60)
    assert probe_video(clip, limits).frame_count == 60


def test_isolated_probe_matches_the_in_process_probe(clip: Path) -> None:
    assert probe_video_isolated(clip) == probe_video(clip)


def test_isolated_probe_carries_the_limit_across(tmp_path: Path) -> None:
    bomb = make_resolution_bomb(tmp_path / "huge.avi")
    with pytest.raises(VideoOverLimit, match="DREAM_MAX_VIDEO_PIXELS") as caught:
        probe_video_isolated(bomb)
    assert caught.value.value == 256_000_000


def test_isolated_probe_is_bounded_in_time(clip: Path) -> None:
    with pytest.raises(NotAVideoError, match=r"could not probe the video within 0.01 s"):
        probe_video_isolated(clip, VideoLimits(probe_timeout_s=0.01))


def test_video_limits_are_validated() -> None:
    with pytest.raises(ValueError, match="max_pixels"):
        VideoLimits(max_pixels=0)
    with pytest.raises(ValueError, match="probe_memory_bytes"):
        VideoLimits(probe_memory_bytes=1024)
