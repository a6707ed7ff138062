"""run_sfm's retry with more SIFT features (SfmParams.retry_peak_threshold): frames left
unregistered send SfM over the frames again at a lower peak threshold, and the result with
more registered frames is the one left in out_dir, its report saying so. One SfM pass
(_run_sfm_once) stands in here, writing what the real one writes (database.db, sparse/N/,
sfm_report.json), so the choice is checked on its own; what the retry gains on real frames
is measured by bench/objects.py (block seed 203: 53 -> 64 of 64 frames)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.reconstruction import sfm as sfm_module
from services.reconstruction.sfm import SfmParams, SfmReport, SfmResult, load_sfm_result


def one_pass(registered_by_threshold: dict):
    calls = []

    def run_once(frames_dir, out_dir, intrinsics, params, frame_times):
        calls.append(params.sift_peak_threshold)
        registered = registered_by_threshold[params.sift_peak_threshold]
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "sparse" / "0").mkdir(parents=True, exist_ok=True)
        (out_dir / "database.db").write_text(str(params.sift_peak_threshold))
        report = SfmReport(
            frames=64, registered=registered, registered_fraction=registered / 64, models=1,
            points=100, observations=500, mean_reprojection_error_px=0.5,
            mean_track_length=5.0, camera=None, timings_s={}, params={},
        )  # fmt: skip
        result = SfmResult(
            registered > 0, "ok" if registered else "no_model", f"{registered} registered",
            report, out_dir, out_dir / "database.db",
            out_dir / "sparse" / "0" if registered else None, Path(frames_dir),
        )  # fmt: skip
        (out_dir / "sfm_report.json").write_text(json.dumps(result.to_dict()))
        return result

    return run_once, calls


@pytest.mark.parametrize(
    ("first", "retry", "kept"),
    [(53, 64, "retry"), (53, 50, "first"), (53, 53, "first"), (0, 40, "retry")],
)
def test_lost_frames_retry_with_more_features_and_keep_the_better_model(
    tmp_path, monkeypatch, first, retry, kept
):
    run_once, calls = one_pass({None: first, 0.004: retry})
    monkeypatch.setattr(sfm_module, "_run_sfm_once", run_once)
    out = tmp_path / "sfm"
    result = sfm_module.run_sfm(tmp_path, out, params=SfmParams(retry_peak_threshold=0.004))
    assert calls == [None, 0.004]
    info = {"peak_threshold": 0.004, "registered_first": first, "registered_retry": retry}
    assert result.report.retry == info | {"kept": kept}
    assert result.report.registered == max(first, retry)
    assert (result.out_dir, result.database_path) == (out, out / "database.db")
    assert result.model_path == out / "sparse" / "0" and not (out / "retry").exists()
    assert (out / "database.db").read_text() == ("0.004" if kept == "retry" else "None")
    # What a later stage reads back from the folder is the kept result.
    again = load_sfm_result(out, tmp_path)
    assert again.report.retry["kept"] == kept and again.model_path == out / "sparse" / "0"


def test_a_full_registration_or_no_retry_threshold_runs_sfm_once(tmp_path, monkeypatch):
    run_once, calls = one_pass({None: 64})
    monkeypatch.setattr(sfm_module, "_run_sfm_once", run_once)
    retrying = SfmParams(retry_peak_threshold=0.004)
    full = sfm_module.run_sfm(tmp_path, tmp_path / "a", params=retrying)
    run_once, calls_off = one_pass({None: 40})
    monkeypatch.setattr(sfm_module, "_run_sfm_once", run_once)
    off = sfm_module.run_sfm(tmp_path, tmp_path / "b", params=SfmParams())
    assert calls == [None] and calls_off == [None]
    assert full.report.retry is None and off.report.retry is None
    with pytest.raises(ValueError, match="retry_peak_threshold"):
        SfmParams(retry_peak_threshold=0.5)
