"""Evaluations of fine-tune checkpoints in a job's twin against the real Postgres, Redis and
MinIO: a 4-step ACT checkpoint trained by a finetune worker is evaluated automatically (the
run's `evaluate`) on 2 held-out layouts by a render worker, one shard per episode, and again on
request in one shard (the same verdicts); the report, the shards, the videos (presigned) and
the machine time are checked; a job whose cameras are not the checkpoint's fails the
evaluation naming both feature lists; a schedule's run gets the default evaluation."""

from __future__ import annotations

import json

import av
import httpx
import pytest

from services.core.dag import stage_key
from services.core.manifest import WorkspaceManifest
from services.planner.taskspec.spec import TaskspecInputs, TaskspecParams, run_taskspec
from services.store.models import FinetuneEvaluation, FinetuneRun, Job, utcnow
from services.training.evaluate import EVALUATION_SALT
from services.workers.evaluation import DEFAULT_AUTOMATIC_EVALUATION, start_automatic_evaluation
from tests.factories.datasets import make_lerobot_dataset
from tests.integration.conftest import wait_for
from tests.integration.test_finetunes import SMALL_ACT, publish_dataset

pytestmark = pytest.mark.timeout(1200)
FINAL = ("succeeded", "failed")


def publish_job_with_twin(rt, tenant_id: str, root) -> str:
    """A published job (publish_dataset) whose taskspec outputs (scene.json, spec.json, made
    by the taskspec stage from its manifest) are where the pipeline leaves them; it has no
    decomposition, so its twin renders the mesh fallback splats."""
    job_id = publish_dataset(rt, tenant_id, root, labels=[])
    with rt.session() as s:
        manifest = WorkspaceManifest.model_validate(s.get(Job, job_id).manifest)
    result = run_taskspec(TaskspecInputs(manifest), TaskspecParams(translator="offline"))
    for name, data in result.files().items():
        rt.store.put_bytes(stage_key(job_id, "taskspec", 0, name), data)
    return job_id


def _wait_evaluation(api, tenant, run_id: str, evaluation_id: str, workers) -> dict:
    url = f"{api.url}/v1/finetunes/{run_id}/evaluations/{evaluation_id}"
    return wait_for(
        lambda: (b := httpx.get(url, headers=tenant.headers).json())["status"] in FINAL and b,
        timeout=600,
        interval=1,
        what=f"evaluation {evaluation_id}",
    )


def _video_frames(data: bytes, path) -> list:
    path.write_bytes(data)
    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


def test_a_checkpoint_is_evaluated_in_the_twin_by_a_render_worker(
    api, runtime, make_tenant, workers, tmp_path
):
    tenant, bob = make_tenant("eval"), make_tenant("bob")
    job = publish_job_with_twin(
        runtime, tenant.tenant_id, make_lerobot_dataset(tmp_path / "a", seed=1, episodes=2)
    )
    small = publish_job_with_twin(
        runtime,
        tenant.tenant_id,
        make_lerobot_dataset(tmp_path / "s", seed=2, episodes=1, size=(32, 24)),
    )
    evaluate = {"episodes": 2, "seed": 3, "max_steps": 3, "episodes_per_shard": 1, "device": "cpu"}
    body = {
        "selector": {"jobs": [job]},
        "policy": "act",
        "steps": 4,
        "batch_size": 2,
        "seed": 0,
        "device": "cpu",
        "save_freq": 2,
        "policy_options": SMALL_ACT,
        "evaluate": evaluate,
    }
    r = httpx.post(f"{api.url}/v1/finetunes", headers=tenant.headers, json=body, timeout=30)
    assert r.status_code == 202, r.text
    run_id = r.json()["id"]
    evaluations_url = f"{api.url}/v1/finetunes/{run_id}/evaluations"
    # No checkpoint yet: nothing to evaluate.
    r = httpx.post(evaluations_url, headers=tenant.headers, json={"episodes": 1})
    assert r.status_code == 422 and "no uploaded checkpoint" in r.json()["detail"], r.text

    workers.start("finetune", "ft")
    workers.start("render", "render")
    done = wait_for(
        lambda: (
            (b := httpx.get(f"{api.url}/v1/finetunes/{run_id}", headers=tenant.headers).json())[
                "status"
            ]
            in ("succeeded", "failed", "cancelled")
            and b
        ),
        timeout=600,
        interval=1,
        what="the fine-tune run",
    )
    assert done["status"] == "succeeded", (done["error"], workers.log_of("ft")[-3000:])

    # The run's `evaluate` started one evaluation of its last checkpoint, in two shards.
    listed = wait_for(
        lambda: httpx.get(evaluations_url, headers=tenant.headers).json(),
        timeout=60,
        what="the automatic evaluation",
    )
    assert len(listed) == 1 and listed[0]["checkpoint_step"] == 4 and listed[0]["job_id"] == job
    auto = _wait_evaluation(api, tenant, run_id, listed[0]["id"], workers)
    assert auto["status"] == "succeeded", (auto["error"], workers.log_of("render")[-3000:])
    assert [
        (x["first_episode"], x["episodes"], x["status"], x["attempts"]) for x in auto["shards"]
    ] == [(0, 1, "succeeded", 1), (1, 1, "succeeded", 1)]
    report = auto["report"]
    assert report["episodes"] == 2 and report["control_steps"] == 6 and report["shards"] == 2
    assert report["seed"] == 3 and report["max_steps"] == 3
    assert 0.0 <= report["success_rate"] <= 1.0
    lo, hi = report["wilson_interval"]
    assert 0.0 <= lo <= report["success_rate"] <= hi <= 1.0
    assert sum(report["failures_by_stage"].values()) == 2 - report["successes"]
    episodes = report["per_episode"]
    assert [e["index"] for e in episodes] == [0, 1]
    assert [e["seed"] for e in episodes] == [[3, EVALUATION_SALT, 0], [3, EVALUATION_SALT, 1]]
    assert all(e["steps"] == 3 for e in episodes)
    # Machine time: one cost per shard, summed.
    assert [c["category"] for c in auto["costs"]] == ["evaluation", "evaluation"]
    assert auto["machine_s"] == pytest.approx(sum(c["seconds"] for c in auto["costs"]))
    assert auto["machine_s"] >= report["machine_s"] > 0 and auto["gpu_s"] == 0

    # The videos (front | wrist, one frame per control step and the last state) and the report,
    # from presigned URLs, under the run's evaluations/{eval}/ prefix.
    prefix = f"finetunes/{tenant.tenant_id}/{run_id}/evaluations/{auto['id']}/"
    assert [v["episode"] for v in auto["videos"]] == [0, 1]
    for v in auto["videos"]:
        assert v["key"] == f"{prefix}videos/episode_{v['episode']:03d}.mp4"
        frames = _video_frames(httpx.get(v["url"], timeout=60).content, tmp_path / "v.mp4")
        assert len(frames) == 4 and frames[0].shape == (48, 128, 3)
        assert frames[0].std() > 0  # a rendered scene, not a blank frame
    stored = httpx.get(auto["report_url"], timeout=60).json()
    assert stored == report
    assert (
        json.loads(runtime.store.get_bytes(prefix + "shards/0001/report.json"))["per_episode"][0][
            "index"
        ]
        == 1
    )

    # Deterministic given (checkpoint, seed): the same episodes in one shard, same verdicts.
    r = httpx.post(
        evaluations_url,
        headers=tenant.headers,
        json={**evaluate, "episodes_per_shard": 2, "step": 4},
    )
    assert r.status_code == 202, r.text
    again = _wait_evaluation(api, tenant, run_id, r.json()["id"], workers)
    assert again["status"] == "succeeded" and len(again["shards"]) == 1, again["error"]
    verdict = lambda e: (e["success"], e["failed_stage"], e["stages_passed"], e["reason"])  # noqa: E731
    assert [verdict(e) for e in again["report"]["per_episode"]] == [verdict(e) for e in episodes]

    # The twin of a job with 32x24 cameras: the 64x48 checkpoint is refused naming both.
    r = httpx.post(
        evaluations_url,
        headers=tenant.headers,
        json={"episodes": 1, "max_steps": 2, "job_id": small, "device": "cpu"},
    )
    assert r.status_code == 202, r.text
    wrong = _wait_evaluation(api, tenant, run_id, r.json()["id"], workers)
    assert wrong["status"] == "failed" and wrong["report"] is None
    assert "(3, 48, 64)" in wrong["error"] and "(3, 24, 32)" in wrong["error"], wrong["error"]
    assert "do not match" in wrong["error"] and wrong["videos"] == []

    # Bad requests and other tenants.
    r = httpx.post(evaluations_url, headers=tenant.headers, json={"episodes": 1, "step": 3})
    assert r.status_code == 422 and "[2, 4]" in r.json()["detail"]
    r = httpx.post(evaluations_url, headers=tenant.headers, json={"episodes": 1, "job_id": "x"})
    assert r.status_code == 422 and "not a succeeded job" in r.json()["detail"]
    assert httpx.get(evaluations_url, headers=bob.headers).status_code == 404
    assert httpx.get(f"{evaluations_url}/{auto['id']}", headers=bob.headers).status_code == 404
    r = httpx.post(evaluations_url, headers=bob.headers, json={"episodes": 1})
    assert r.status_code == 404
    assert len(httpx.get(evaluations_url, headers=tenant.headers).json()) == 3


def test_a_scheduled_run_gets_the_default_evaluation(runtime, make_tenant, tmp_path):
    from services.store import repo

    tenant = make_tenant("auto")
    job = publish_job_with_twin(
        runtime, tenant.tenant_id, make_lerobot_dataset(tmp_path / "a", seed=4, episodes=1)
    )
    checkpoints = [
        {"step": 2, "prefix": "p/2/", "files": []},
        {"step": 6, "prefix": "p/6/", "files": []},
    ]
    with runtime.session() as s:
        schedule = repo.create_finetune_schedule(
            s,
            tenant_id=tenant.tenant_id,
            template={"selector": {"jobs": [job]}},
            cron=None,
            every_s=3600,
            on_new_demos=None,
            enabled=True,
            anchor_at=utcnow(),
            next_fire_at=None,
        )
        runs = {}
        for name, schedule_id, request in [
            ("scheduled", schedule.id, {"selector": {"jobs": [job]}}),
            ("one_off", None, {"selector": {"jobs": [job]}}),
            ("opted_out", schedule.id, {"selector": {"jobs": [job]}, "evaluate": {"episodes": 0}}),
        ]:
            run = repo.create_finetune_run(
                s,
                tenant_id=tenant.tenant_id,
                request=request,
                dataset_job_ids=[job],
                schedule_id=schedule_id,
            )
            run.status, run.checkpoints = "succeeded", checkpoints
            runs[name] = run.id
    made = {name: start_automatic_evaluation(runtime, run_id) for name, run_id in runs.items()}
    assert made["one_off"] is None and made["opted_out"] is None and made["scheduled"]
    with runtime.session() as s:
        ev = s.get(FinetuneEvaluation, made["scheduled"])
        assert ev.run_id == runs["scheduled"] and ev.checkpoint_step == 6 and ev.job_id == job
        assert ev.request["episodes"] == DEFAULT_AUTOMATIC_EVALUATION["episodes"]
        assert ev.request["seed"] == DEFAULT_AUTOMATIC_EVALUATION["seed"] and ev.shards == 2
        assert ev.status == "queued"
        assert s.get(FinetuneRun, runs["one_off"]).status == "succeeded"
        # Its checkpoints are made up: a render worker of a later test that receives these
        # shards must skip them (shards of an ended evaluation are never claimed).
        ev.status, ev.error = "failed", "test: not run"
