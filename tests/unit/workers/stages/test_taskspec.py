"""Unit tests of the `taskspec` stage adapter (services/workers/stages/taskspec.py): spec.json and
scene.json written under the shard's keys with the metrics, and an untranslatable instruction
failing the shard."""

from __future__ import annotations

import json

import pytest

from services.core.manifest import parse_manifest
from services.core.scene import SceneDescription
from services.planner.taskspec.atoms import TaskSpecError
from services.store.objects import LocalObjectStore
from services.workers.registry import ShardContext, load_stages
from tests.factories.paths import EXAMPLES


def test_taskspec_stage_writes_spec_and_scene(tmp_path):
    stages = load_stages("services.workers.stages.taskspec")
    manifest = parse_manifest((EXAMPLES / "fruit_packing" / "manifest.json").read_text())
    store = LocalObjectStore(tmp_path / "store")
    ctx = ShardContext(
        job_id="job1",
        tenant_id="t1",
        stage="taskspec",
        shard=0,
        shards=1,
        attempt=1,
        manifest=manifest,
        upload_key="uploads/job1/video",
        store=store,
        workdir=tmp_path / "work",
    )
    outcome = stages["taskspec"].run(ctx)
    keys = sorted(a.key for a in outcome.artifacts)
    assert keys == [ctx.key("scene.json"), ctx.key("spec.json")]
    spec = json.loads(store.get_bytes(ctx.key("spec.json")))
    assert spec["goals"] == ["On(banana, red_plate)", "On(peach, red_plate)"]
    scene = SceneDescription.model_validate_json(store.get_bytes(ctx.key("scene.json")))
    assert [o.name for o in scene.objects] == ["banana", "peach", "red_plate"]
    assert outcome.metrics["goals"] == spec["goals"]
    assert outcome.metrics["translator"] == "offline"
    assert outcome.metrics["rubric_stages"][:2] == ["reach:banana", "grasp:banana"]


def test_taskspec_stage_fails_closed_on_an_untranslatable_instruction(tmp_path):
    stages = load_stages("services.workers.stages.taskspec")
    data = json.loads((EXAMPLES / "fruit_packing" / "manifest.json").read_text())
    data["instruction"] = "juggle the fruits"
    ctx = ShardContext(
        job_id="job2",
        tenant_id="t1",
        stage="taskspec",
        shard=0,
        shards=1,
        attempt=1,
        manifest=parse_manifest(data),
        upload_key="uploads/job2/video",
        store=LocalObjectStore(tmp_path / "store"),
        workdir=tmp_path / "work",
    )
    with pytest.raises(TaskSpecError, match="known action"):
        stages["taskspec"].run(ctx)
