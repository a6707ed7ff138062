"""The compose file stays valid (Debian's docker-compose validates it offline)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_docker_compose_config_is_valid():
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.fail("docker-compose is missing: deploy/scripts/install-deps.sh installs it")
    result = subprocess.run(
        [
            exe,
            "-f",
            str(ROOT / "docker-compose.yml"),
            "--env-file",
            str(ROOT / "deploy" / ".env.example"),
            "config",
            "-q",
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
