"""Unit tests of the costs view (services/api/costs.py) and its routes, on a migrated SQLite
database (embedded mode's real store): the split from the records, which demonstrations count,
break-even, CSV shape, the SVG plot, tenant isolation and parameter validation."""

from __future__ import annotations

import csv
import io
import math
import xml.etree.ElementTree as ET
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from services.api.app import create_app
from services.api.costs import CSV_COLUMNS, build_job_costs, cost_plot_svg, job_costs
from services.core.costs import CostItem, machine_costs
from services.store import repo
from services.store.models import Job, StageRun
from services.workers.executor import open_embedded

SVG = "{http://www.w3.org/2000/svg}"
T0 = datetime(2026, 3, 1, 12, 0, tzinfo=UTC)


@pytest.fixture
def rt(tmp_path: Path):
    return open_embedded(tmp_path / "rt")


def make_job(
    rt,
    tenant_id: str,
    *,
    status: str = "succeeded",
    shards: dict[str, tuple[float, float]] | None = None,
    published: int | None = None,
    rendered: int = 0,
    target_demos: int = 100,
    created_at: datetime = T0,
) -> str:
    """A job whose stage shards ran one after another, each (wall_s, cpu_s), with their
    machine cost entries, 60 s of declared capture and 30 s of task specification."""
    shards = shards or {}
    with rt.session() as s:
        job = Job(tenant_id=tenant_id, status=status, instruction="put the block in the bowl",
                  manifest={"generation": {"target_demos": target_demos}}, dag=[],
                  upload_key="uploads/x", upload_size=1, upload_sha256="0" * 64,
                  created_at=created_at)
        s.add(job)
        s.flush()
        repo.add_costs(s, job_id=job.id, items=[
            CostItem("human", "capture", 60.0, "declared"),
            CostItem("human", "task_specification", 30.0, "declared")])
        clock = created_at
        for stage, (wall, cpu) in shards.items():
            metrics = {}
            if stage == "publish" and published is not None:
                metrics = {"episodes": published}
            if stage == "render":
                metrics = {"episodes": rendered}
            s.add(StageRun(job_id=job.id, stage=stage, shard=0, queue="q", state="succeeded",
                           started_at=clock, finished_at=clock + timedelta(seconds=wall),
                           wall_s=wall, cpu_s=cpu, metrics=metrics))
            clock += timedelta(seconds=wall)
            repo.add_costs(s, job_id=job.id, items=machine_costs(wall, cpu, "cpu"), stage=stage,
                           shard=0, attempt=1)
        return job.id


FULL = {"ingest": (2.0, 1.0), "reconstruct": (600.0, 590.0), "align": (10.0, 9.0),
        "decompose": (20.0, 19.0), "taskspec": (1.0, 0.5), "tamp": (1500.0, 1490.0),
        "augment": (100.0, 99.0), "render": (250.0, 240.0), "assemble": (40.0, 30.0),
        "publish": (10.0, 5.0)}


def costs_of(rt, job_id: str, **kwargs):
    with rt.session() as s:
        return job_costs(s, s.get(Job, job_id), **kwargs)


def test_published_job_splits_into_fixed_and_marginal_that_add_up(rt):
    tenant = _tenant(rt, "acme")
    costs = costs_of(rt, make_job(rt, tenant, shards=FULL, published=1000, rendered=1000))
    assert costs.accepted_demos.basis == "published_episodes" and costs.accepted_demos.count == 1000
    assert costs.human_by_category == {"capture": 60.0, "task_specification": 30.0}
    assert costs.fixed.machine_wall_s == 2 + 600 + 10 + 20 + 1 + 1500
    assert costs.fixed.total_s == 90 + 2133
    assert costs.marginal.machine_wall_s == 400.0 and costs.marginal.wall_s_per_demo == 0.4
    assert costs.machine_wall_s == sum(w for w, _ in FULL.values())
    assert costs.fixed.machine_wall_s + costs.marginal.wall_s_per_demo * 1000 == pytest.approx(
        costs.machine_wall_s)
    be = costs.break_even
    assert be.teleop_s_per_demo == 30.0 and be.demos == math.ceil(2223 / (30 - 0.4)) == 76
    # Shards ran back to back: the elapsed wall-clock equals the machine seconds here.
    assert costs.wall_clock.fixed_s == costs.fixed.total_s
    assert costs.wall_clock.break_even.demos == be.demos
    assert [s.stage for s in costs.machine_by_stage] == list(FULL)
    assert costs.machine_gpu_s is None


def test_teleop_rate_changes_the_break_even_and_a_fast_rate_never_breaks_even(rt):
    tenant = _tenant(rt, "acme")
    job_id = make_job(rt, tenant, shards=FULL, published=1000, rendered=1000)
    assert costs_of(rt, job_id, teleop_s_per_demo=60).break_even.demos == math.ceil(
        2223 / 59.6)
    slow = costs_of(rt, job_id, teleop_s_per_demo=0.3).break_even
    assert slow.demos is None and "never breaks even" in slow.reason


def test_which_demonstrations_count_while_running_and_after_a_failure(rt):
    tenant = _tenant(rt, "acme")
    running = costs_of(rt, make_job(rt, tenant, status="running", shards={"tamp": (5.0, 5.0)},
                                    target_demos=40))
    assert (running.accepted_demos.basis, running.accepted_demos.count) == ("target_demos", 40)
    assert running.marginal.wall_s_per_demo == 0.0 and running.break_even.demos == 4
    rendering = costs_of(rt, make_job(rt, tenant, status="running", rendered=7, shards={
        "tamp": (5.0, 5.0), "augment": (7.0, 7.0), "render": (7.0, 6.0)}))
    assert (rendering.accepted_demos.basis, rendering.accepted_demos.count) == (
        "rendered_episodes", 7)
    assert rendering.marginal.wall_s_per_demo == 2.0
    failed = costs_of(rt, make_job(rt, tenant, status="failed", shards={"tamp": (5.0, 5.0)}))
    assert (failed.accepted_demos.basis, failed.accepted_demos.count) == ("none", 0)
    assert failed.marginal.wall_s_per_demo is None
    assert failed.break_even.demos is None and "no accepted" in failed.break_even.reason
    assert failed.wall_clock.marginal_elapsed_s is None


def test_gpu_seconds_appear_only_where_a_shard_recorded_them(rt):
    tenant = _tenant(rt, "acme")
    job_id = make_job(rt, tenant, shards={"render": (10.0, 2.0)}, rendered=5, status="running")
    with rt.session() as s:
        repo.add_costs(s, job_id=job_id, items=[CostItem("machine", "gpu", 8.5, "measured")],
                       stage="render", shard=0, attempt=1)
    costs = costs_of(rt, job_id)
    assert costs.machine_gpu_s == 8.5
    assert [(s.stage, s.gpu_s) for s in costs.machine_by_stage] == [("render", 8.5)]


def test_plot_is_well_formed_svg_with_a_labelled_crossing_per_teleop_rate(rt):
    tenant = _tenant(rt, "acme")
    costs = costs_of(rt, make_job(rt, tenant, shards=FULL, published=1000, rendered=1000))
    root = ET.fromstring(cost_plot_svg(costs))
    assert root.tag == f"{SVG}svg"
    crossings = {
        g.get("data-teleop-s-per-demo"): g for g in root.iter(f"{SVG}g")
        if g.get("class") == "crossing"
    }
    assert set(crossings) == {"12", "30", "60"}
    for rate, group in crossings.items():
        expected = math.ceil(costs.fixed.total_s / (float(rate) - 0.4))
        assert group.get("data-demos") == str(expected)
        assert group.find(f"{SVG}circle") is not None
        assert group.find(f"{SVG}text").text == f"n*={expected}"
    assert crossings["30"].get("data-demos") == str(costs.break_even.demos)
    ticks = [g for g in root.iter(f"{SVG}g") if (g.get("class") or "").startswith("tick")]
    assert len(ticks) >= 6
    legend = next(g for g in root.iter(f"{SVG}g") if g.get("class") == "legend")
    assert "teleop 30 s/demo: n*=" in "".join(legend.itertext())


def test_plot_says_so_when_generation_never_breaks_even_or_nothing_was_accepted(rt):
    tenant = _tenant(rt, "acme")
    slow = {"tamp": (10.0, 10.0), "render": (200.0, 200.0)}  # 20 s per demo
    costs = costs_of(rt, make_job(rt, tenant, shards=slow, rendered=10, status="running"))
    root = ET.fromstring(cost_plot_svg(costs))
    crossings = [g.get("data-teleop-s-per-demo") for g in root.iter(f"{SVG}g")
                 if g.get("class") == "crossing"]
    assert crossings == ["30", "60"]
    assert "teleop 12 s/demo: never breaks even" in "".join(root.itertext())
    failed = costs_of(rt, make_job(rt, tenant, status="failed", shards={"tamp": (5.0, 5.0)}))
    text = "".join(ET.fromstring(cost_plot_svg(failed)).itertext())
    assert "no accepted demonstrations" in text


def test_the_view_is_built_from_records_alone(rt):
    tenant = _tenant(rt, "acme")
    job_id = make_job(rt, tenant, shards=FULL, published=1000, rendered=1000)
    with rt.session() as s:
        job = s.get(Job, job_id)
        rebuilt = build_job_costs(job, list(job.stages), repo.list_costs(s, job_id=job_id))
    assert rebuilt == costs_of(rt, job_id)


# ---- routes ---------------------------------------------------------------------------------


def _tenant(rt, name: str) -> str:
    with rt.session() as s:
        return repo.create_tenant(s, name=name).id


def _key(rt, tenant_id: str) -> dict[str, str]:
    with rt.session() as s:
        _, key = repo.create_api_key(s, tenant_id=tenant_id)
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture
def client(rt):
    with TestClient(create_app(rt.settings)) as c:
        yield c


def test_job_costs_route_json_csv_and_isolation(rt, client):
    acme, other = _tenant(rt, "acme"), _tenant(rt, "other")
    job_id = make_job(rt, acme, shards=FULL, published=1000, rendered=1000)
    headers = _key(rt, acme)
    body = client.get(f"/v1/jobs/{job_id}/costs", headers=headers).json()
    assert body["break_even"]["formula"].startswith("n* = ceil(")
    assert body["break_even"]["demos"] == 76 and body["accepted_demos"]["count"] == 1000
    assert client.get(f"/v1/jobs/{job_id}/costs?teleop_s_per_demo=12",
                      headers=headers).json()["break_even"]["demos"] == math.ceil(2223 / 11.6)
    response = client.get(f"/v1/jobs/{job_id}/costs",
                          headers={**headers, "Accept": "text/csv"})
    assert response.headers["content-type"].startswith("text/csv")
    rows = list(csv.reader(io.StringIO(response.text)))
    assert rows[0] == list(CSV_COLUMNS) and len(rows) == 2
    row = dict(zip(rows[0], rows[1], strict=True))
    assert (row["job_id"], row["break_even_demos"], row["machine_gpu_s"]) == (job_id, "76", "")
    svg = client.get(f"/v1/jobs/{job_id}/costs.svg", headers=headers)
    assert svg.headers["content-type"].startswith("image/svg+xml")
    ET.fromstring(svg.text)
    intruder = _key(rt, other)
    for path in (f"/v1/jobs/{job_id}/costs", f"/v1/jobs/{job_id}/costs.svg"):
        assert client.get(path, headers=intruder).status_code == 404
        assert client.get(path).status_code == 401


@pytest.mark.parametrize("rate", ["0", "-3", "abc", "nan", "inf"])
def test_teleop_rate_must_be_a_positive_number(rt, client, rate):
    acme = _tenant(rt, "acme")
    job_id = make_job(rt, acme, shards=FULL, published=1000, rendered=1000)
    headers = _key(rt, acme)
    assert client.get(f"/v1/jobs/{job_id}/costs?teleop_s_per_demo={rate}",
                      headers=headers).status_code == 422
    assert client.get(f"/v1/costs?teleop_s_per_demo={rate}", headers=headers).status_code == 422


def test_tenant_costs_filter_by_creation_time_and_total_the_rows(rt, client):
    acme, other = _tenant(rt, "acme"), _tenant(rt, "other")
    early = make_job(rt, acme, shards=FULL, published=1000, rendered=1000, created_at=T0)
    late = make_job(rt, acme, shards={"tamp": (50.0, 40.0)}, status="failed",
                    created_at=T0 + timedelta(days=2))
    make_job(rt, other, shards=FULL, published=10, rendered=10, created_at=T0)
    headers = _key(rt, acme)
    body = client.get("/v1/costs", headers=headers).json()
    assert [r["job_id"] for r in body["items"]] == [early, late]
    assert body["totals"]["jobs"] == 2 and body["totals"]["accepted_demos"] == 1000
    assert body["totals"]["machine_wall_s"] == pytest.approx(
        sum(w for w, _ in FULL.values()) + 50.0)
    window = {"since": (T0 + timedelta(days=1)).isoformat(),
              "until": (T0 + timedelta(days=3)).isoformat()}
    body = client.get("/v1/costs", params=window, headers=headers).json()
    assert [r["job_id"] for r in body["items"]] == [late]
    naive = client.get("/v1/costs", params={"until": "2026-03-01T12:00:01"}, headers=headers)
    assert [r["job_id"] for r in naive.json()["items"]] == [early]  # no zone: read as UTC
    response = client.get("/v1/costs", headers={**headers, "Accept": "text/csv"})
    rows = list(csv.reader(io.StringIO(response.text)))
    assert rows[0] == list(CSV_COLUMNS) and [r[0] for r in rows[1:]] == [early, late]
    assert all(len(r) == len(CSV_COLUMNS) for r in rows)


@pytest.mark.parametrize("params", [{"since": "yesterday"}, {"until": "2026-13-01"},
                                    {"since": "2026-03-02T00:00:00Z",
                                     "until": "2026-03-01T00:00:00Z"}])
def test_tenant_costs_reject_bad_time_ranges(rt, client, params):
    headers = _key(rt, _tenant(rt, "acme"))
    assert client.get("/v1/costs", params=params, headers=headers).status_code == 422
