"""The planning half of a job through the real orchestrator (embedded: SQLite, local store):
ingest -> taskspec -> tamp -> augment on the shipped BlockIntoBowl manifest, with the
reconstruction stages left out of this test's DAG (their own tests cover them). The tamp
shard's demos and the augment shards' accepted trials land under their deterministic keys,
the elastic augment stage grows until the target is accepted, and the job records it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from services.core.dag import DagNode, Queue
from services.core.manifest import parse_manifest
from services.store.models import Job, StageRun
from services.workers.executor import local_tenant_id
from tests.e2e.cost_checks import assert_costs_add_up
from tests.e2e.helpers import run_embedded_job

pytestmark = pytest.mark.e2e

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "block_into_bowl"
DAG = [
    DagNode("ingest", Queue.INGEST, (), 1),
    DagNode("taskspec", Queue.TASKSPEC, ("ingest",), 1),
    DagNode("tamp", Queue.TAMP, ("taskspec",), 1),
    DagNode("augment", Queue.AUGMENT, ("tamp",), 1),
]


def test_a_job_plans_source_demos_and_augments_them(tmp_path, small_video):
    data = json.loads((EXAMPLE / "manifest.json").read_text())
    data["generation"].update(
        {"source_demos": 2, "target_demos": 4, "augment_trials_per_shard": 3, "seed": 4}
    )
    rt, job = run_embedded_job(tmp_path / "rt", parse_manifest(data), small_video, DAG)
    assert (job.status, job.error) == ("succeeded", None)
    with rt.session() as s:
        job = s.get(Job, job.id)
        rows = s.scalars(select(StageRun).where(StageRun.job_id == job.id)).all()
        augment = sorted((r for r in rows if r.stage == "augment"), key=lambda r: r.shard)
        tamp = next(r for r in rows if r.stage == "tamp")
        dag_shards = {d["stage"]: d["shards"] for d in job.dag}
    assert tamp.metrics["demos"] == 2 and tamp.metrics["success_rate"] > 0
    # 3 trials per shard cannot give 4 accepted: the orchestrator added shards.
    assert len(augment) >= 2 and dag_shards["augment"] == len(augment)
    assert sum(r.metrics["accepted"] for r in augment) >= 4
    assert [r.metrics["first_trial"] for r in augment] == [3 * i for i in range(len(augment))]
    store = rt.store
    keys = store.list(f"jobs/{job.id}/tamp/0/")
    assert sum(k.endswith(".npz") for k in keys) == 2
    assert f"jobs/{job.id}/tamp/0/report.json" in keys
    accepted = sorted(
        k for i in range(len(augment)) for k in store.list(f"jobs/{job.id}/augment/{i}/trials/")
    )
    assert len(accepted) >= 4
    # An accepted trial is a full trajectory in the source-demo schema.
    path = tmp_path / "t.npz"
    store.get_file(accepted[0], path)
    with np.load(path) as npz:
        assert npz["arm_q"].shape[1] == 7 and len(npz["t"]) == len(npz["operator"]) > 20


DATASET_DAG = [
    *DAG,
    DagNode("render", Queue.RENDER, ("augment",), 1),
    DagNode("assemble", Queue.ASSEMBLE, ("render",), 1),
    DagNode("publish", Queue.ASSEMBLE, ("assemble",), 1),
]


def test_accepted_trials_become_a_published_lerobot_dataset(tmp_path, small_video):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from services.planner.tamp.demos import SourceDemo

    data = json.loads((EXAMPLE / "manifest.json").read_text())
    data["generation"].update(
        {
            "source_demos": 2,
            "target_demos": 2,
            "augment_trials_per_shard": 4,
            "seed": 5,
            "width": 96,
            "height": 72,
        }
    )
    rt, job = run_embedded_job(tmp_path / "rt", parse_manifest(data), small_video, DATASET_DAG)
    assert (job.status, job.error) == ("succeeded", None)
    store = rt.store
    prefix = f"datasets/{local_tenant_id(rt)}/{job.id}/"
    keys = store.list(prefix)
    manifest = json.loads(store.get_bytes(prefix + "_dream_complete.json"))
    assert manifest["episodes"] == 2 and len(manifest["files"]) == len(keys) - 1
    root = tmp_path / "pulled"
    for key in keys:
        path = root / key[len(prefix) :]
        path.parent.mkdir(parents=True, exist_ok=True)
        store.get_file(key, path)
    ds = LeRobotDataset(f"dream/{job.id}", root=root)
    assert ds.num_episodes == 2
    # Episode 0 is the first accepted trial; its state rows are the recorded joints.
    trials = sorted(
        (k for k in store.list(f"jobs/{job.id}/augment/") if k.endswith(".npz")),
        key=lambda k: int(k.rsplit("/", 1)[1][:-4]),
    )
    store.get_file(trials[0], tmp_path / "t0.npz")
    first = SourceDemo.load(tmp_path / "t0.npz")
    assert ds.num_frames == len(first) + len(SourceDemo.load(_get(store, trials[1], tmp_path)))
    for i in (0, len(first) // 2, len(first) - 1):
        state = ds[i]["observation.state"].numpy()
        np.testing.assert_allclose(state[:7], first.arm_q[i], atol=1e-6)
    frame = ds[0]
    assert tuple(frame["observation.images.front"].shape) == (3, 72, 96)
    assert tuple(frame["observation.images.wrist"].shape) == (3, 72, 96)
    assert "README.md" in {f["path"] for f in manifest["files"]}
    # The costs endpoint on this job: fixed + marginal add up to the recorded machine time.
    costs = assert_costs_add_up(rt, job.id)
    assert costs["accepted_demos"]["count"] == manifest["episodes"]


def _get(store, key: str, tmp_path: Path) -> Path:
    path = tmp_path / key.rsplit("/", 1)[1]
    store.get_file(key, path)
    return path
