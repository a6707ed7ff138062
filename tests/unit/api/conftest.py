"""Fixtures of the upload parser's tests (test_uploads.py, test_uploads_objects.py): the small
video's bytes and an empty spool directory."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture
def video_bytes(small_video: Path) -> bytes:
    return small_video.read_bytes()


@pytest.fixture
def tmp_dir(tmp_path: Path) -> Path:
    path = tmp_path / "uploads"
    path.mkdir()
    return path
