"""`dream scene compose` and `dream capture synth` as a user runs them: outputs on success,
exit 2 with the offending field on bad input."""

from __future__ import annotations

import json
import subprocess
import sys

from services.core.manifest import parse_manifest
from tests.factories.paths import REPO_ROOT

ROOT = REPO_ROOT
EXAMPLE = ROOT / "examples" / "block_into_bowl"


def dream(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_scene_compose_writes_scene_and_preview(tmp_path):
    result = dream("scene", "compose", str(EXAMPLE / "manifest.json"), "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "scene.json").is_file() and (tmp_path / "preview.png").is_file()


def test_scene_compose_names_the_bad_field(tmp_path):
    manifest = json.loads((EXAMPLE / "manifest.json").read_text())
    manifest["objects"][0]["asset"] = "teapot"
    manifest["objects"][1]["initial_pose"]["position"] = [3.0, 0.0, 0.03]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(manifest))
    result = dream("scene", "compose", str(bad), "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert "objects[0].asset" in result.stderr and "teapot" in result.stderr


def test_capture_synth_writes_what_a_user_uploads(tmp_path):
    result = dream("capture", "synth", "--scene", str(EXAMPLE / "scene.json"), "--out",
                   str(tmp_path), "--seed", "1", "--frames", "6", "--width", "160",
                   "--height", "120", "--robot", "panda")
    assert result.returncode == 0, result.stderr
    for name in ("capture.mp4", "fixed_camera.png", "wrist_camera.png", "ground_truth.json"):
        assert (tmp_path / name).is_file(), name
    manifest = parse_manifest((tmp_path / "manifest.json").read_text())
    assert manifest.robot.name == "panda"
    truth = json.loads((tmp_path / "ground_truth.json").read_text())
    assert len(truth["frames"]) == 6
