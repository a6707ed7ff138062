"""The costs endpoints against the real API server, Postgres, Redis and MinIO: a job submitted
with curl's multipart body whose ingest ran on a real worker process; its costs (JSON, CSV,
SVG), the tenant listing over a time range, and another tenant's 404."""

from __future__ import annotations

import csv
import io
import json
import math
import xml.etree.ElementTree as ET
from datetime import UTC, datetime, timedelta

import httpx

from services.api.costs import CSV_COLUMNS
from tests.factories.manifest import make_manifest
from tests.integration.conftest import wait_for


def _ingest_done(api, tenant, job_id):
    job = httpx.get(f"{api.url}/v1/jobs/{job_id}", headers=tenant.headers).json()
    [ingest] = [s for s in job["stages"] if s["stage"] == "ingest"]
    return job if ingest["state"] in ("succeeded", "failed") else None


def test_costs_of_a_running_job_and_of_the_tenant(api, workers, make_tenant, small_video):
    tenant, intruder = make_tenant(), make_tenant("intruder")
    workers.start("ingest", "ingest-costs")  # taskspec has no worker: the job stays running
    manifest = make_manifest(until="taskspec", ingest={"frame_count": 12}, target_demos=40)
    before = datetime.now(UTC) - timedelta(seconds=1)
    with open(small_video, "rb") as fh:
        response = httpx.post(
            f"{api.url}/v1/jobs",
            headers=tenant.headers,
            files={"video": ("capture.mp4", fh, "video/mp4"),
                   "manifest": ("manifest.json", json.dumps(manifest), "application/json")},
            timeout=60,
        )
    assert response.status_code == 202, response.text
    job_id = response.json()["id"]
    try:
        job = wait_for(lambda: _ingest_done(api, tenant, job_id), timeout=90, what="ingest")
        assert job["status"] == "running", (job, workers.log_of("ingest-costs")[-3000:])
        recorded_wall = sum(c["seconds"] for c in job["costs"]["entries"]
                            if (c["kind"], c["category"]) == ("machine", "wall"))

        costs = httpx.get(f"{api.url}/v1/jobs/{job_id}/costs", headers=tenant.headers).json()
        assert costs["accepted_demos"] == {
            "count": 40, "basis": "target_demos",
            "description": costs["accepted_demos"]["description"]}
        assert [s["stage"] for s in costs["machine_by_stage"]] == ["ingest"]
        assert recorded_wall > 0
        assert math.isclose(costs["fixed"]["machine_wall_s"], recorded_wall, abs_tol=1e-3)
        assert costs["human_seconds"] == job["costs"]["human_seconds"]
        assert costs["fixed"]["total_s"] == round(
            costs["human_seconds"] + costs["fixed"]["machine_wall_s"], 4)
        assert costs["marginal"]["wall_s_per_demo"] == 0.0
        be = costs["break_even"]
        assert be["demos"] == math.ceil(be["fixed_s"] / (30.0 - 0.0))
        # taskspec (a fixed stage) has not run: the fixed part's elapsed time is not known yet.
        assert costs["wall_clock"]["fixed_elapsed_s"] is None
        assert costs["wall_clock"]["break_even"] is None

        table = httpx.get(f"{api.url}/v1/jobs/{job_id}/costs?teleop_s_per_demo=12",
                          headers={**tenant.headers, "Accept": "text/csv"})
        header, row = list(csv.reader(io.StringIO(table.text)))
        assert tuple(header) == CSV_COLUMNS
        fields = dict(zip(header, row, strict=True))
        assert fields["break_even_demos"] == str(math.ceil(be["fixed_s"] / 12.0))
        plot = httpx.get(f"{api.url}/v1/jobs/{job_id}/costs.svg", headers=tenant.headers)
        assert plot.headers["content-type"].startswith("image/svg+xml")
        marks = [g.get("data-demos") for g in ET.fromstring(plot.text).iter()
                 if g.get("class") == "crossing"]
        assert marks == [str(math.ceil(be["fixed_s"] / r)) for r in (12.0, 30.0, 60.0)]

        window = {"since": before.isoformat(), "until": (before + timedelta(hours=1)).isoformat()}
        listing = httpx.get(f"{api.url}/v1/costs", params=window, headers=tenant.headers).json()
        assert [r["job_id"] for r in listing["items"]] == [job_id]
        assert listing["totals"]["machine_wall_s"] == costs["machine_wall_s"]
        later = {"since": (before + timedelta(hours=1)).isoformat()}
        assert httpx.get(f"{api.url}/v1/costs", params=later,
                         headers=tenant.headers).json()["items"] == []
        bad = httpx.get(f"{api.url}/v1/costs", params={"since": "last week"},
                        headers=tenant.headers)
        assert bad.status_code == 422

        for path in (f"/v1/jobs/{job_id}/costs", f"/v1/jobs/{job_id}/costs.svg"):
            assert httpx.get(api.url + path, headers=intruder.headers).status_code == 404
        assert httpx.get(f"{api.url}/v1/costs", headers=intruder.headers).json()["items"] == []
    finally:
        httpx.post(f"{api.url}/v1/jobs/{job_id}/cancel", headers=tenant.headers)
