"""Captures that cannot be reconstructed fail the whole job (embedded orchestrator, the
default DAG) at the first stage that can tell, with a message a user can act on, and no
planning or rendering stage ever starts: a blank video at ingest, a too-short one at the SfM
gate before any splat training, one that never shows the robot at the alignment check that
`reconstruct` runs before splat training."""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pytest
from sqlalchemy import select

from services.core.manifest import parse_manifest
from services.store.models import StageRun
from services.synthetic.capture import synthesize_capture
from tests.e2e.helpers import run_embedded_job
from tests.factories.video import make_video

pytestmark = pytest.mark.e2e

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "block_into_bowl"


def _blank_video(path: Path, *, frames: int = 72) -> Path:
    """A grey 3 s clip: decodable, but nothing for SfM to match."""
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=24)
        stream.width, stream.height, stream.pix_fmt = 320, 240, "yuv420p"
        grey = np.full((240, 320, 3), 128, np.uint8)
        for _ in range(frames):
            for packet in stream.encode(av.VideoFrame.from_ndarray(grey, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def _run(tmp_path: Path, video: Path, manifest_path: Path = EXAMPLE / "manifest.json", stills=None):
    manifest = parse_manifest(json.loads(manifest_path.read_text()))
    rt, job = run_embedded_job(tmp_path / "rt", manifest, video, stills=stills)
    with rt.session() as s:
        rows = s.scalars(select(StageRun).where(StageRun.job_id == job.id)).all()
        started = {r.stage: r.state for r in rows if r.attempts > 0}
    return job, started


def test_a_blank_capture_fails_the_job_at_ingest_with_an_actionable_message(tmp_path):
    job, started = _run(tmp_path, _blank_video(tmp_path / "blank.mp4"))
    assert job.status == "failed"
    assert "ingest" in job.error and "featureless" in job.error, job.error
    assert started.get("ingest") == "failed"
    later = {"reconstruct", "align", "decompose", "tamp", "augment", "render", "assemble"}
    assert not later & set(started), started


def test_a_capture_too_short_to_reconstruct_fails_at_the_sfm_gate_before_training(tmp_path):
    # Four distinct frames pass sampling and all register, but cannot make a workspace.
    job, started = _run(tmp_path, make_video(tmp_path / "short.mp4", frames=4, fps=4))
    assert job.status == "failed"
    assert "reconstruct" in job.error and "registered frames 4 < 12" in job.error, job.error
    assert "too short" in job.error
    assert started.get("reconstruct") == "failed"
    later = {"align", "decompose", "tamp", "augment", "render", "assemble"}
    assert not later & set(started), started


def test_a_capture_that_never_shows_the_robot_fails_before_splat_training(tmp_path):
    # The stills show the robot and anchor the model, but the video missed it: no
    # cross-check and no robot splats are possible.
    capture = synthesize_capture(
        EXAMPLE / "manifest.json",
        tmp_path / "capture",
        seed=3,
        frames=48,
        size=(480, 360),
        robot_in_video=False,
    )
    stills = {"fixed_still": capture.fixed_image, "wrist_still": capture.wrist_image}
    job, started = _run(tmp_path, capture.video, capture.manifest, stills)
    assert job.status == "failed"
    assert "reconstruct" in job.error and "checked before splat training" in job.error
    assert "reconstructed points on the robot" in job.error, job.error
    assert "the robot is not in view" in job.error
    assert started.get("reconstruct") == "failed"
    later = {"align", "decompose", "tamp", "augment", "render", "assemble"}
    assert not later & set(started), started
