"""reconstruct_object on a short synthetic orbit, then again with reuse_work: the second call
takes the first's SfM model and trained splat and runs only the cut, the mesh and the
collision pieces (what bench/objects.py --reuse-work measures settings with)."""

from __future__ import annotations

import dataclasses
import json

import pytest

from services.reconstruction.frames import FrameSamplingParams
from services.reconstruction.objects import reconstruct_object
from services.reconstruction.objects.params import ObjectGates, ObjectParams, object_splat_preset
from services.synthetic.object_capture import synthesize_object_capture

pytestmark = pytest.mark.timeout(900)


def test_a_second_call_reuses_the_sfm_and_the_splat(tmp_path):
    capture = synthesize_object_capture(
        "banana", tmp_path / "capture", seed=4, duration_s=8.0
    )
    size = tuple(json.loads(capture.ground_truth.read_text())["size_m"])
    params = ObjectParams(
        frames=FrameSamplingParams(frame_count=40, max_side=480),
        splat=object_splat_preset(
            iterations=200, densify_from=50, densify_until=150, eval_every=200,
            sh_degree=0, max_gaussians=8000,
        ),
        mesh_resolution=48,
        # 200 steps leave a thin object: the test is of reuse, not of the quality gates.
        gates=ObjectGates(min_object_gaussians=20),
    )  # fmt: skip
    out = tmp_path / "object"
    first = reconstruct_object(capture.video, size, out, params)
    assert first.visual_mesh is not None, first.reason
    trained = json.loads(first.report_path.read_text())
    assert "reused" not in trained["splat"]
    # The orbit's frame times reach SfM: its rolling-shutter refinement ran (a global-shutter
    # render, so nothing significant is found and nothing applied).
    shutter = trained["sfm"]["rolling_shutter"]
    assert shutter["estimated"] and not shutter["applied"], shutter
    splat_file = out / "work" / "scene_splat.ply"
    stamp = splat_file.stat().st_mtime_ns

    again = reconstruct_object(
        capture.video, size, out, dataclasses.replace(params, max_scale_fraction=0.0),
        reuse_work=True,
    )  # fmt: skip
    report = json.loads(again.report_path.read_text())
    assert report["splat"] == {"reused": str(splat_file)}
    assert splat_file.stat().st_mtime_ns == stamp  # not retrained, not rewritten
    assert report["params"]["max_scale_fraction"] == 0.0
    assert again.timings_s["splat_s"] < 0.2 * first.timings_s["splat_s"]
    assert again.extent_m == pytest.approx(first.extent_m, rel=0.02)
    # Against the capture's truth: the metrics, and the scale measured on the SfM cameras
    # (the volume split into the scale's part and the shape's). 200 steps leave part of the
    # banana out of the cut, its extents short and the scale from them ~1.46x the truth's.
    from services.cli.objects import write_truth_metrics

    metrics = write_truth_metrics(out, json.loads(capture.ground_truth.read_text()))
    assert 1.0 < metrics["scale_ratio_to_truth"] < 2.0, metrics
    assert metrics["volume_ratio_at_true_scale"] == pytest.approx(
        metrics["volume_ratio"] / metrics["scale_ratio_to_truth"] ** 3
    )
    assert json.loads(again.report_path.read_text())["ground_truth"]["scale_ratio_to_truth"]
