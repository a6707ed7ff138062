"""Synthetic object captures: a short orbit of one library object on the table, its ground
truth (mesh, pose, size) consistent with what the video shows, and a seed fixing the bytes."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("pybullet")
av = pytest.importorskip("av")

from services.core.errors import InvalidInput  # noqa: E402
from services.synthetic.object_capture import (  # noqa: E402
    synthesize_object_capture,
    true_object_mesh,
)

TINY = {"duration_s": 1.0, "size": (96, 72)}


@pytest.fixture(scope="module")
def peach_capture(tmp_path_factory):
    return synthesize_object_capture("peach", tmp_path_factory.mktemp("peach"), seed=4, **TINY)


def test_the_capture_is_a_video_and_a_ground_truth(peach_capture):
    truth = json.loads(peach_capture.ground_truth.read_text())
    with av.open(str(peach_capture.video)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 30 == len(truth["frames"])
    assert frames[0].shape == (72, 96, 3)
    assert truth["asset"] == "peach"
    vertices, _ = true_object_mesh(truth)
    # resting on the table top, at its size
    assert abs(vertices[:, 2].min()) < 1e-6
    np.testing.assert_allclose(np.sort(np.ptp(vertices, 0)), np.sort(truth["size_m"]), rtol=0.08)


def test_the_object_is_in_the_middle_of_every_frame(peach_capture):
    truth = json.loads(peach_capture.ground_truth.read_text())
    centre = np.asarray(truth["table_from_object"])[:3, 3]
    for frame in truth["frames"][::7]:
        pose = np.asarray(frame["table_from_camera"])
        local = (centre - pose[:3, 3]) @ pose[:3, :3]
        k = frame["intrinsics"]
        u, v = k["fx"] * local[0] / local[2] + k["cx"], k["fy"] * local[1] / local[2] + k["cy"]
        assert local[2] > 0
        assert 0.25 * 96 < u < 0.75 * 96 and 0.2 * 72 < v < 0.8 * 72


def test_a_seed_fixes_the_bytes_and_bad_input_is_refused(peach_capture, tmp_path):
    again = synthesize_object_capture("peach", tmp_path / "again", seed=4, **TINY)
    assert again.video.read_bytes() == peach_capture.video.read_bytes()
    with pytest.raises(InvalidInput):
        synthesize_object_capture("no_such_thing", tmp_path / "x", seed=0, **TINY)
