"""Unit tests of `dream taskspec` (services/cli/stages.py `taskspec_main`): the spec as JSON on
stdout, an instruction and a scene.json as inputs, and the reason with exit 2."""

from __future__ import annotations

import json

from services.cli.stages import taskspec_main
from tests.factories.paths import EXAMPLES


def test_taskspec_main_prints_the_spec_as_json(capfd):
    assert taskspec_main(EXAMPLES / "fruit_packing" / "manifest.json") == 0
    out = capfd.readouterr().out
    data = json.loads(out)  # nothing but the JSON on stdout
    assert data["goals"] == ["On(banana, red_plate)", "On(peach, red_plate)"]
    assert set(data) == {"instruction", "goals", "initial_state", "rubric", "translator"}


def test_taskspec_main_takes_an_instruction_and_a_scene_json(capfd):
    path = EXAMPLES / "block_into_bowl" / "scene.json"
    assert taskspec_main(path, instruction="Please place the blue cube in the bowl.") == 0
    assert json.loads(capfd.readouterr().out)["goals"] == ["In(blue_block, red_bowl)"]


def test_taskspec_main_reports_why_and_returns_2(capfd, tmp_path):
    manifest = EXAMPLES / "fruit_packing" / "manifest.json"
    assert taskspec_main(manifest, instruction="put the teapot on the plate") == 2
    captured = capfd.readouterr()
    assert "'the teapot': no object in the scene is called 'teapot'" in captured.err
    assert captured.out == ""
    assert taskspec_main(tmp_path / "missing.json") == 2
    assert "no manifest or scene file" in capfd.readouterr().err
    (tmp_path / "bad.json").write_text("{not json")
    assert taskspec_main(tmp_path / "bad.json") == 2
    assert "is not JSON" in capfd.readouterr().err
