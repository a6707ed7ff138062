"""Pages of a job report's stage rows and cost entries and of a job's artifacts, against a
real API server: the default answer is unchanged for a job under the page size, and walking
the `next` links returns every row once, in order."""

from __future__ import annotations

import httpx

from services.core.dag import Queue
from services.store import repo
from tests.integration.helpers import node, submit_dag
from tests.integration.test_tenant_isolation import cancel_jobs

# 23 fan-out shards and a collector on a queue no worker of these tests listens to.
WAITING_FANOUT = [
    node("debug_fanout", 23, queue=Queue.RENDER),
    node("debug_collect", after=("debug_fanout",), queue=Queue.RENDER),
]


class _Object:
    def __init__(self, key: str) -> None:
        self.key, self.size, self.sha256 = key, 3, "0" * 64


def _walk(client: httpx.Client, url: str, items, next_of) -> tuple[list, int]:
    seen, pages = [], 0
    while url is not None:
        response = client.get(url)
        assert response.status_code == 200, response.text
        body = response.json()
        seen += items(body)
        url, pages = next_of(body), pages + 1
    return seen, pages


def test_stage_rows_cost_entries_and_artifacts_come_in_pages(
    api, runtime, make_tenant, small_video
):
    tenant = make_tenant("pages")
    job_id = submit_dag(runtime, tenant.tenant_id, small_video, WAITING_FANOUT)
    keys = [f"jobs/{tenant.tenant_id}/{job_id}/debug_fanout/{i}/out-{i:02d}.json" for i in range(7)]
    with runtime.session() as s:
        for i, key in enumerate(keys):
            repo.record_artifacts(s, job_id=job_id, stage="debug_fanout", shard=i,
                                  objects=[_Object(key)])
        repo.record_artifacts(s, job_id=job_id, stage="debug_collect", shard=0,
                              objects=[_Object(f"jobs/{tenant.tenant_id}/{job_id}/collect.json")])
    client = httpx.Client(base_url=api.url, headers=tenant.headers, timeout=30)
    try:
        whole = client.get(f"/v1/jobs/{job_id}").json()
        rows = [(r["stage"], r["shard"]) for r in whole["stages"]]
        assert len(rows) == whole["stages_total"] == 24 and whole["stages_next"] is None
        entries = whole["costs"]["entries"]
        assert len(entries) == whole["cost_entries_total"] >= 1
        assert whole["cost_entries_next"] is None

        paged, pages = _walk(
            client,
            f"/v1/jobs/{job_id}?stages_limit=5",
            lambda b: [(r["stage"], r["shard"]) for r in b["stages"]],
            lambda b: b["stages_next"],
        )
        assert paged == rows and pages == 5  # 5 + 5 + 5 + 5 + 4
        first = client.get(f"/v1/jobs/{job_id}?stages_limit=5").json()
        # Every page keeps the summary of all rows.
        assert first["stage_summary"] == whole["stage_summary"]
        assert first["costs"]["human_seconds"] == whole["costs"]["human_seconds"]

        costs, cost_pages = _walk(
            client,
            f"/v1/jobs/{job_id}?costs_limit=1",
            lambda b: b["costs"]["entries"],
            lambda b: b["cost_entries_next"],
        )
        assert costs == entries and cost_pages == len(entries)

        listed = client.get(f"/v1/jobs/{job_id}/artifacts").json()
        assert listed["next"] is None and len(listed["items"]) == 8
        art, art_pages = _walk(
            client,
            f"/v1/jobs/{job_id}/artifacts?limit=3&stage=debug_fanout",
            lambda b: [i["key"] for i in b["items"]],
            lambda b: b["next"],
        )
        assert art == sorted(keys) and art_pages == 3  # 3 + 3 + 1, the stage filter kept

        assert client.get(f"/v1/jobs/{job_id}?stages_limit=0").status_code == 422
        assert client.get(f"/v1/jobs/{job_id}/artifacts?limit=5001").status_code == 422
    finally:
        client.close()
        cancel_jobs(runtime, job_id)
