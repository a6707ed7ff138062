"""Shared fixtures: factories for videos and manifests (seeded), and the repository root."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.factories.video import make_video


@pytest.fixture(scope="session")
def small_video(tmp_path_factory) -> Path:
    """A 2 s, 320x240 capture with a few blurred frames."""
    return make_video(
        tmp_path_factory.mktemp("video") / "capture.mp4",
        frames=60,
        size=(320, 240),
        fps=30,
        seed=3,
        blur_frames=range(20, 24),
    )
