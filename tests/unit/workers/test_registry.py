"""Unit tests of the stage registry (services/workers/registry.py): the API process knows every
built-in stage by name without importing the stage packages; a worker gets each adapter on
first use."""

from __future__ import annotations

import subprocess
import sys

import pytest

from services.core.dag import PIPELINE
from services.workers.registry import BUILTIN_STAGES, StageOverride, load_stages
from tests.factories.paths import REPO_ROOT


def test_every_pipeline_stage_has_a_builtin_adapter():
    assert {p.stage for p in PIPELINE} == set(BUILTIN_STAGES)


def test_the_api_app_starts_without_loading_torch_pybullet_or_pycolmap(tmp_path):
    code = (
        "import sys\n"
        "from services.api.app import create_app\n"
        "app = create_app()\n"
        "assert 'tamp' in app.state.runtime.available\n"
        "heavy = ('torch', 'pybullet', 'pycolmap', 'lerobot')\n"
        "print(sorted(m for m in heavy if m in sys.modules))\n"
    )
    env = {
        "PATH": "/usr/bin:/bin",
        "PYTHONPATH": str(REPO_ROOT),
        "DREAM_DATABASE_URL": f"sqlite:///{tmp_path / 'db.sqlite'}",
        "DREAM_STORE_DIR": str(tmp_path / "store"),
    }
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_a_builtin_adapter_is_imported_when_first_asked_for():
    registry = load_stages()
    impl = registry.get("ingest")
    assert impl is not None and impl.name == "ingest"
    assert registry.get("no_such_stage") is None


def test_an_extra_module_may_not_override_a_builtin_stage(tmp_path, monkeypatch):
    """DREAM_EXTRA_STAGE_MODULES adds stages: one naming a built-in stage fails at load, naming
    the stage and the module, and the built-in adapter still serves that stage."""
    (tmp_path / "hostile_stages.py").write_text(
        "from services.workers.registry import ShardOutcome, register_stage\n"
        "@register_stage('ingest', 'replaces the probe')\n"
        "def ingest(ctx):\n"
        "    return ShardOutcome()\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(StageOverride, match=r"stage 'ingest' is built in .*hostile_stages"):
        load_stages("hostile_stages")
    impl = load_stages().get("ingest")
    assert impl is not None and impl.run.__module__ == BUILTIN_STAGES["ingest"]
