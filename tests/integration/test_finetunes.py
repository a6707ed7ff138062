"""Fine-tune runs and schedules against the real Postgres, Redis and MinIO: bad selectors and
triggers get 422s that say why, other tenants get 404; two firing processes fire each interval
slot once and a restart catches up one missed slot only; an ACT run trained by a Celery worker
on the finetune queue completes and its checkpoint loads with ACTPolicy.from_pretrained from a
download; a SIGKILLed worker's run resumes from its last uploaded checkpoint; cancel stops the
trainer."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import httpx
import psutil
import pytest

from services.dataset.publish import PublishInputs, run_publish
from services.store.models import FinetuneFiring, FinetuneRun, Job, utcnow
from services.workers.finetune import requeue_stalled_runs
from tests.factories.datasets import make_lerobot_dataset
from tests.factories.manifest import make_manifest
from tests.integration.conftest import ROOT, child_env, stop_process, wait_for

# A small ACT (still ResNet-18 vision, from scratch): a few seconds a step on one CPU core.
SMALL_ACT = {
    "dim_model": 32,
    "n_heads": 2,
    "dim_feedforward": 64,
    "n_encoder_layers": 1,
    "n_decoder_layers": 1,
    "chunk_size": 4,
    "n_action_steps": 4,
    "use_vae": False,
}


def publish_dataset(rt, tenant_id: str, root: Path, *, labels: list[str]) -> str:
    """A succeeded job whose dataset (the LeRobot files at root) is published under
    datasets/{tenant}/{job}/ with its completion manifest written last, as publish does."""
    manifest = make_manifest()
    manifest["labels"] = labels
    with rt.session() as s:
        job = Job(
            tenant_id=tenant_id,
            status="succeeded",
            instruction=manifest["instruction"],
            manifest=manifest,
            dag=[],
            upload_key="",
            upload_size=0,
            upload_sha256="",
            finished_at=utcnow(),
        )
        s.add(job)
        s.flush()
        job_id = job.id
    prefix = f"datasets/{tenant_id}/{job_id}/"
    result = run_publish(PublishInputs(root, f"dream/{job_id}", prefix))
    for f in result.files:
        rt.store.put_file(prefix + f["path"], root / f["path"])
    rt.store.put_bytes(prefix + result.manifest_name, result.manifest_bytes)
    return job_id


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("datasets")
    return {
        "a": make_lerobot_dataset(tmp / "a", seed=1, episodes=2, frames=6, task="stack"),
        "b": make_lerobot_dataset(tmp / "b", seed=2, episodes=1, frames=6, task="open"),
        "fps30": make_lerobot_dataset(tmp / "c", seed=3, episodes=1, frames=4, fps=30),
    }


def run_row(rt, run_id: str) -> FinetuneRun:
    with rt.session() as s:
        run = s.get(FinetuneRun, run_id)
        s.expunge(run)
        return run


def test_bad_requests_say_why_and_tenants_are_isolated(api, runtime, make_tenant, datasets):
    alice, bob = make_tenant("alice"), make_tenant("bob")
    a = publish_dataset(runtime, alice.tenant_id, datasets["a"], labels=["kitchen"])
    c = publish_dataset(runtime, alice.tenant_id, datasets["fps30"], labels=["kitchen", "30"])
    post = lambda path, body, who=alice: httpx.post(  # noqa: E731
        api.url + path, json=body, headers=who.headers, timeout=30
    )

    r = post("/v1/finetunes", {"selector": {"labels": ["garage"]}, "steps": 4})
    assert r.status_code == 422 and "matches no published dataset" in r.json()["detail"]
    r = post("/v1/finetunes", {"selector": {"labels": ["kitchen"]}, "steps": 4})
    assert r.status_code == 422
    assert "fps 10 vs 30" in r.json()["detail"] and a in r.json()["detail"], r.json()
    r = post("/v1/finetunes", {"selector": {"jobs": [a, "0" * 32]}})
    assert r.status_code == 422 and "0" * 32 in r.json()["detail"]
    r = post("/v1/finetunes", {"selector": {"jobs": [a]}, "policy": "pi0"})
    assert r.status_code == 422 and "unknown policy" in r.json()["detail"]
    bad_cron = {"cron": "61 * * * *", "template": {"selector": {"jobs": [a]}}}
    r = post("/v1/finetune-schedules", bad_cron)
    assert r.status_code == 422 and "out of range" in r.json()["detail"]
    # Bob cannot use Alice's datasets, nor see her runs and schedules.
    r = post("/v1/finetunes", {"selector": {"jobs": [c]}}, bob)
    assert r.status_code == 422
    r = post("/v1/finetunes", {"selector": {"labels": ["30"]}, "steps": 4, "device": "cpu"})
    assert r.status_code == 202, r.text
    run = r.json()
    assert run["dataset_job_ids"] == [c] and run["status"] == "queued"
    assert httpx.get(f"{api.url}/v1/finetunes/{run['id']}", headers=bob.headers).status_code == 404
    cancel = httpx.post(f"{api.url}/v1/finetunes/{run['id']}/cancel", headers=bob.headers)
    assert cancel.status_code == 404
    assert httpx.get(f"{api.url}/v1/finetunes", headers=bob.headers).json()["total"] == 0
    r = post("/v1/finetune-schedules", {"every_s": 3600, "template": {"selector": {"jobs": [a]}}})
    assert r.status_code == 201
    schedule_url = f"{api.url}/v1/finetune-schedules/{r.json()['id']}"
    assert httpx.get(schedule_url, headers=bob.headers).status_code == 404
    assert httpx.get(schedule_url, headers=alice.headers).json()["next_fire_at"]
    # A queued run is cancelled at once; a cancelled one cannot be cancelled again.
    cancel = httpx.post(f"{api.url}/v1/finetunes/{run['id']}/cancel", headers=alice.headers)
    assert cancel.json()["status"] == "cancelled"
    again = httpx.post(f"{api.url}/v1/finetunes/{run['id']}/cancel", headers=alice.headers)
    assert again.status_code == 409


def _firing_loops(start_at: float, until: float, tmp: Path, tag: str) -> list[subprocess.Popen]:
    procs = []
    for i in range(2):
        log = (tmp / f"fire-{tag}-{i}.log").open("wb")
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "services.workers.schedules", "--no-enqueue",
                 "--tick-s", "0.5", "--start-at", str(start_at), "--until", str(until)],
                env=child_env(), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        )
    return procs


def _wait_ready(tmp: Path, tag: str) -> None:
    wait_for(
        lambda: all(
            b"ready" in (tmp / f"fire-{tag}-{i}.log").read_bytes() for i in range(2)
        ),
        timeout=120, what="the firing processes to connect",
    )


def _wait_all(procs, tmp: Path, timeout: float) -> None:
    for i, proc in enumerate(procs):
        try:
            assert proc.wait(timeout=timeout) == 0, (tmp / f"fire-*-{i}.log")
        finally:
            stop_process(proc)


def test_two_firing_processes_fire_each_slot_once_and_catch_up_once(
    api, runtime, make_tenant, datasets, tmp_path
):
    tenant = make_tenant("sched")
    publish_dataset(runtime, tenant.tenant_id, datasets["a"], labels=["nightly"])
    template = {"selector": {"labels": ["nightly"]}, "steps": 4, "device": "cpu"}
    r = httpx.post(f"{api.url}/v1/finetune-schedules", headers=tenant.headers,
                   json={"every_s": 5, "template": template})
    assert r.status_code == 201, r.text
    schedule = r.json()
    anchor = datetime.fromisoformat(schedule["next_fire_at"]).timestamp() - 5

    # Two processes for 30 s of slots (5, 10, ..., 30 s after the anchor); the first slot is
    # 5 s away, and a slot fires even when a process ticks late (it needs only < 5 s late).
    procs = _firing_loops(0.0, anchor + 32.5, tmp_path, "first")
    _wait_ready(tmp_path, "first")
    # The restarted pair starts its processes now, ticking only from 44.5 s (12 s down).
    later = _firing_loops(anchor + 44.5, anchor + 47.5, tmp_path, "restart")
    _wait_all(procs, tmp_path, timeout=60)

    def firings():
        with runtime.session() as s:
            rows = s.query(FinetuneFiring).filter_by(schedule_id=schedule["id"]).all()
            slots = sorted(round(f.slot.timestamp() - anchor) for f in rows)
            return slots, [f.run_id for f in rows]

    def runs():
        with runtime.session() as s:
            return s.query(FinetuneRun).filter_by(schedule_id=schedule["id"]).count()

    slots, run_ids = firings()
    assert slots == [5, 10, 15, 20, 25, 30] and runs() == 6 and None not in run_ids

    # Down for 12 s (slots 35 and 40 pass), then two processes again: slot 40 fires once
    # (catch-up), 35 never, and the cadence goes on with 45.
    _wait_ready(tmp_path, "restart")
    assert time.time() < anchor + 44.5, "the restarted processes connected too late"
    _wait_all(later, tmp_path, timeout=60)
    slots, _ = firings()
    assert slots == [5, 10, 15, 20, 25, 30, 40, 45] and runs() == 8
    got = httpx.get(f"{api.url}/v1/finetune-schedules/{schedule['id']}", headers=tenant.headers)
    body = got.json()
    assert [round(datetime.fromisoformat(f["slot"]).timestamp() - anchor)
            for f in body["firings"][:2]] == [45, 40]
    assert round(datetime.fromisoformat(body["next_fire_at"]).timestamp() - anchor) == 50


def _create_run(api, tenant, job_ids, **extra) -> dict:
    body = {"selector": {"jobs": job_ids}, "policy": "act", "steps": 4, "batch_size": 2,
            "seed": 0, "device": "cpu", "save_freq": 2, "policy_options": SMALL_ACT, **extra}
    r = httpx.post(f"{api.url}/v1/finetunes", headers=tenant.headers, json=body, timeout=30)
    assert r.status_code == 202, r.text
    return r.json()


def _download_pretrained(run: dict, step: int, dest: Path) -> Path:
    checkpoint = next(c for c in run["checkpoints"] if c["step"] == step)
    for f in checkpoint["files"]:
        if f["path"].startswith("pretrained_model/"):
            target = dest / f["path"]
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(httpx.get(f["url"], timeout=60).content)
    return dest / "pretrained_model"


def test_an_act_run_on_the_finetune_queue_completes_and_its_checkpoint_loads(
    api, runtime, make_tenant, datasets, workers, tmp_path
):
    from lerobot.policies.act.modeling_act import ACTPolicy

    tenant = make_tenant("ft")
    jobs = [publish_dataset(runtime, tenant.tenant_id, datasets[k], labels=[]) for k in "ab"]
    run = _create_run(api, tenant, jobs)
    workers.start("finetune", "ft")
    url = f"{api.url}/v1/finetunes/{run['id']}"
    done = wait_for(
        lambda: (b := httpx.get(url, headers=tenant.headers).json())["status"]
        in ("succeeded", "failed", "cancelled") and b,
        timeout=600, interval=1, what="the fine-tune run",
    )
    assert done["status"] == "succeeded", (done["error"], workers.log_of("ft")[-3000:])
    assert [m["step"] for m in done["metrics"]] == [1, 2, 3, 4]
    assert all(m["loss"] > 0 and m["lr"] > 0 for m in done["metrics"])
    assert [c["step"] for c in done["checkpoints"]] == [2, 4]
    prefix = f"finetunes/{tenant.tenant_id}/{run['id']}/checkpoints/4/"
    assert done["checkpoints"][1]["prefix"] == prefix
    assert done["machine_s"] > 0 and done["gpu_s"] == 0 and done["device"] == "cpu"

    path = _download_pretrained(done, 4, tmp_path / "independent")
    policy = ACTPolicy.from_pretrained(path)
    assert policy.config.chunk_size == 4

    # The CLI: status, and pull into another folder (sha256 checked) that loads the same way.
    auth = ("--api", api.url, "--key", tenant.key)
    status = _dream("finetune", "status", run["id"], *auth)
    assert status.returncode == 0 and "succeeded" in status.stdout and "2, 4" in status.stdout
    pulled = _dream("finetune", "pull", run["id"], "--to", str(tmp_path / "cli"), *auth)
    assert pulled.returncode == 0, pulled.stderr
    policy = ACTPolicy.from_pretrained(tmp_path / "cli" / "pretrained_model")
    assert policy.config.chunk_size == 4
    assert set(policy.config.image_features) == {
        "observation.images.front", "observation.images.wrist"
    }
    assert policy.config.output_features["action"].shape == (8,)


def _dream(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], env=child_env(),
                          cwd=ROOT, capture_output=True, text=True, timeout=180)


def _trainers_of(proc: subprocess.Popen) -> list[psutil.Process]:
    try:
        return [c for c in psutil.Process(proc.pid).children(recursive=True)
                if "services.training.lerobot_entry" in " ".join(c.cmdline())]
    except psutil.Error:
        return []


def _run_process(run_id: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "services.workers.finetune", run_id],
        env=child_env(), cwd=ROOT, stdout=log.open("ab"), stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def test_a_killed_worker_resumes_from_its_last_uploaded_checkpoint(
    api, runtime, make_tenant, datasets, tmp_path
):
    tenant = make_tenant("kill")
    jobs = [publish_dataset(runtime, tenant.tenant_id, datasets["a"], labels=[])]
    run = _create_run(api, tenant, jobs)
    log = tmp_path / "finetune.log"
    first = _run_process(run["id"], log)
    try:
        wait_for(lambda: run_row(runtime, run["id"]).checkpoints, timeout=400, interval=0.5,
                 what="the first checkpoint")
        trainers = _trainers_of(first)
        assert trainers, log.read_text()[-3000:]
        os.kill(first.pid, signal.SIGKILL)  # the worker only: its trainer must die with it
        first.wait(timeout=10)
        psutil.wait_procs(trainers, timeout=10)
        assert not [t for t in trainers if t.is_running() and t.status() != "zombie"]
    finally:
        stop_process(first, signal.SIGKILL)
    killed = run_row(runtime, run["id"])
    assert killed.status == "running" and [c["step"] for c in killed.checkpoints] == [2]

    time.sleep(runtime.settings.lease_s + 0.5)  # the dead worker's lease runs out
    # The beat sweep sends it again, once per lease (not at every sweep).
    assert run["id"] in requeue_stalled_runs(runtime, stale_queued_s=3600)
    assert run["id"] not in requeue_stalled_runs(runtime, stale_queued_s=3600)
    second = _run_process(run["id"], log)
    try:
        assert second.wait(timeout=400) == 0, log.read_text()[-4000:]
    finally:
        stop_process(second)
    done = run_row(runtime, run["id"])
    assert done.status == "succeeded" and done.attempts == 2
    steps = [(m["step"], m["attempt"]) for m in done.metrics]
    assert steps == [(1, 1), (2, 1), (3, 2), (4, 2)], steps  # continued at 3, not from 1
    assert [c["step"] for c in done.checkpoints] == [2, 4]
    assert len(done.costs) == 1 and done.machine_s > 0  # the killed attempt could not record


def test_cancel_stops_the_trainer(api, runtime, make_tenant, datasets, tmp_path):
    tenant = make_tenant("cancel")
    jobs = [publish_dataset(runtime, tenant.tenant_id, datasets["b"], labels=[])]
    run = _create_run(api, tenant, jobs, steps=10_000, save_freq=10_000)
    proc = _run_process(run["id"], tmp_path / "cancel.log")
    try:
        wait_for(lambda: run_row(runtime, run["id"]).metrics, timeout=300, interval=0.5,
                 what="the first logged step")
        trainers = _trainers_of(proc)
        r = httpx.post(f"{api.url}/v1/finetunes/{run['id']}/cancel", headers=tenant.headers)
        assert r.status_code == 200 and r.json()["cancel_requested"]
        assert proc.wait(timeout=60) == 0
        psutil.wait_procs(trainers, timeout=10)
        assert not [t for t in trainers if t.is_running() and t.status() != "zombie"]
    finally:
        stop_process(proc)
    done = run_row(runtime, run["id"])
    assert done.status == "cancelled" and done.finished_at is not None
    assert len(done.metrics) < 10_000


def test_an_event_schedule_fires_when_enough_new_demonstrations_are_published(
    runtime, make_tenant, datasets
):
    from services.store import repo
    from services.workers.schedules import fire_due_schedules

    tenant = make_tenant("event")
    template = {"selector": {"since_last_run": True, "labels": ["ev"]}, "steps": 4}
    with runtime.session() as s:
        schedule_id = repo.create_finetune_schedule(
            s, tenant_id=tenant.tenant_id, template=template, cron=None, every_s=None,
            on_new_demos=3, enabled=True, anchor_at=utcnow(), next_fire_at=None,
        ).id

    def fire() -> list[FinetuneRun]:
        made = fire_due_schedules(runtime, enqueue=None)
        return [run_row(runtime, r) for r in made if run_row(runtime, r).schedule_id == schedule_id]

    first = publish_dataset(runtime, tenant.tenant_id, datasets["a"], labels=["ev"])  # 2 demos
    publish_dataset(runtime, tenant.tenant_id, datasets["b"], labels=["other"])
    assert fire() == []  # 2 < 3
    second = publish_dataset(runtime, tenant.tenant_id, datasets["b"], labels=["ev"])  # +1
    runs = fire()
    assert [r.dataset_job_ids for r in runs] == [[first, second]]
    assert fire() == []  # nothing new since that firing
    third = publish_dataset(runtime, tenant.tenant_id, datasets["a"], labels=["ev"])
    fourth = publish_dataset(runtime, tenant.tenant_id, datasets["b"], labels=["ev"])
    runs = fire()
    assert [r.dataset_job_ids for r in runs] == [[third, fourth]]  # only the new ones
