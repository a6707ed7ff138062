"""Checks of a finished embedded job's costs through the API layer (FastAPI's TestClient on the
job's own embedded database): fixed + marginal add up to the recorded machine time and the
break-even is the formula applied to the response's own numbers."""

from __future__ import annotations

import csv
import io
import math
import xml.etree.ElementTree as ET

from fastapi.testclient import TestClient
from sqlalchemy import select

from services.api.app import create_app
from services.store import repo
from services.store.models import CostEntry, Job
from services.workers.runner import Runtime


def assert_costs_add_up(rt: Runtime, job_id: str) -> dict:
    """GET /v1/jobs/{id}/costs (JSON, CSV, SVG) as the job's tenant; returns the JSON body."""
    with rt.session() as s:
        tenant_id = s.get(Job, job_id).tenant_id
        _, key = repo.create_api_key(s, tenant_id=tenant_id, label="cost check")
        entries = list(s.scalars(select(CostEntry).where(CostEntry.job_id == job_id)))
    recorded_wall = sum(e.seconds for e in entries if (e.kind, e.category) == ("machine", "wall"))
    recorded_human = sum(e.seconds for e in entries if e.kind == "human")
    headers = {"Authorization": f"Bearer {key}"}
    with TestClient(create_app(rt.settings)) as client:
        response = client.get(f"/v1/jobs/{job_id}/costs", headers=headers)
        assert response.status_code == 200, response.text
        body = response.json()
        fixed, marginal, demos = body["fixed"], body["marginal"], body["accepted_demos"]
        assert recorded_wall > 0 and body["machine_wall_s"] > 0
        assert math.isclose(body["machine_wall_s"], recorded_wall, abs_tol=1e-3)
        assert math.isclose(body["human_seconds"], recorded_human, abs_tol=1e-3)
        assert demos["basis"] == "published_episodes" and demos["count"] > 0
        assert fixed["machine_wall_s"] > 0 and marginal["machine_wall_s"] > 0
        total = fixed["machine_wall_s"] + marginal["wall_s_per_demo"] * demos["count"]
        assert math.isclose(total + body["other_machine_wall_s"], recorded_wall, abs_tol=1e-3)
        assert math.isclose(fixed["total_s"], fixed["human_s"] + fixed["machine_wall_s"],
                            abs_tol=1e-3)
        be = body["break_even"]
        assert be["formula"] == "n* = ceil(fixed_s / (teleop_s_per_demo - marginal_s_per_demo))"
        assert (be["fixed_s"], be["marginal_s_per_demo"]) == (
            fixed["total_s"], marginal["wall_s_per_demo"])
        if be["marginal_s_per_demo"] < be["teleop_s_per_demo"]:
            expected = math.ceil(
                be["fixed_s"] / (be["teleop_s_per_demo"] - be["marginal_s_per_demo"]))
            assert be["demos"] == expected and be["reason"] is None
        else:
            assert be["demos"] is None and "never breaks even" in be["reason"]
        table = client.get(f"/v1/jobs/{job_id}/costs", headers={**headers, "Accept": "text/csv"})
        header, row = list(csv.reader(io.StringIO(table.text)))
        assert dict(zip(header, row, strict=True))["job_id"] == job_id
        plot = client.get(f"/v1/jobs/{job_id}/costs.svg", headers=headers)
        assert plot.headers["content-type"].startswith("image/svg+xml")
        ET.fromstring(plot.text)
    return body
