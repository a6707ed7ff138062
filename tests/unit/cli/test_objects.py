"""`dream object reconstruct` and `dream capture synth-object`: argument handling at the edge
(the reconstruction itself is tested in tests/unit/reconstruction/objects and benched)."""

from __future__ import annotations

from typer.testing import CliRunner

from services.cli.main import app

runner = CliRunner()


def test_size_m_takes_one_or_three_lengths(tmp_path):
    video = tmp_path / "capture.mp4"
    video.write_bytes(b"\x00")
    for bad in (["0.1", "0.2"], ["0.1", "x", "0.2"]):
        result = runner.invoke(
            app,
            [
                "object",
                "reconstruct",
                "--video",
                str(video),
                "--size-m",
                *bad,
                "--out",
                str(tmp_path / "o"),
            ],
        )
        assert result.exit_code == 2, result.output
    assert not (tmp_path / "o" / "report.json").exists()


def test_synth_object_refuses_an_unknown_asset(tmp_path):
    result = runner.invoke(
        app, ["capture", "synth-object", "--asset", "no_such_asset", "--out", str(tmp_path)]
    )
    assert result.exit_code == 2
    assert "unknown asset" in result.output
