"""The stage entry points the worker adapters and `dream reconstruct` share: infeasible input
is a result with the adapter's reason, not an exception; every threshold is a QualityGates
field with the value the adapters used."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from services.core.manifest import parse_manifest
from services.reconstruction.align.gates import QualityGates
from services.reconstruction.run import ReconstructInputs, ReconstructParams, run_reconstruct
from services.reconstruction.splat import SplatTrainParams
from tests.factories.manifest import make_manifest

pytest.importorskip("pycolmap")


def test_reconstruct_with_too_few_frames_is_a_result_saying_why(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(2):
        Image.fromarray(np.full((48, 64, 3), 40 * i, np.uint8)).save(frames / f"f{i:03d}.png")
    manifest = parse_manifest(json.dumps(make_manifest()))
    seen: list[str] = []
    result = run_reconstruct(
        ReconstructInputs(frames, manifest, tmp_path / "out"),
        ReconstructParams(SplatTrainParams.preset("demo")),
        progress=lambda fraction, message: seen.append(message),
    )
    assert not result.success
    assert result.reason.startswith("reconstruction failed: only 2 frame(s)")
    assert result.splat is None and result.alignment_check is None
    assert seen and seen[0].startswith("SfM on 2 frames")
    assert result.metrics["sfm"]["registered"] == 0


def test_the_adapters_thresholds_live_in_quality_gates():
    gates = QualityGates()
    assert gates.min_splat_psnr_db == 18.0
    assert gates.max_background_near_robot_fraction == 0.01
