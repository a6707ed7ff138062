"""/ui/finetunes: a tenant's fine-tune schedules with their last and next firings and recent
firings, and its runs with step, loss and checkpoints; never another tenant's."""

from __future__ import annotations

from datetime import timedelta

from services.store import repo
from services.store.models import utcnow
from tests.unit.api.dashboard.conftest import sign_in


def _schedule_with_a_firing(rt, tenant_id: str) -> tuple[str, str]:
    now = utcnow().replace(microsecond=0)
    with rt.session() as s:
        schedule = repo.create_finetune_schedule(
            s,
            tenant_id=tenant_id,
            template={"selector": {"labels": ["nightly"]}, "policy": "act", "steps": 40},
            cron=None,
            every_s=3600,
            on_new_demos=None,
            enabled=True,
            anchor_at=now - timedelta(hours=1),
            next_fire_at=now + timedelta(hours=1),
        )
        schedule.last_fired_at = now
        run = repo.create_finetune_run(
            s,
            tenant_id=tenant_id,
            request={"policy": "act", "steps": 40},
            dataset_job_ids=["jobaaaaaaaa"],
            schedule_id=schedule.id,
        )
        run.status = "running"
        run.metrics = [{"step": 10, "loss": 0.5}, {"step": 20, "loss": 0.25}]
        run.checkpoints = [{"step": 20, "prefix": "p", "files": []}]
        firing = repo.record_firing(s, schedule_id=schedule.id, slot=now, fired_by="beat-1")
        firing.run_id = run.id
        return schedule.id, run.id


def test_the_page_shows_schedules_firings_and_runs(rt, client, make_tenant):
    acme = make_tenant("acme")
    schedule_id, run_id = _schedule_with_a_firing(rt, acme.tenant_id)
    sign_in(client, acme.key)
    page = client.get("/ui/finetunes")
    assert page.status_code == 200
    html = page.text
    assert f'data-schedule="{schedule_id}"' in html and "every 1 h" in html
    assert f'data-run="{run_id}"' in html
    assert "20 / 40" in html and "0.2500" in html  # the last logged step and its loss
    assert f"→ <code>{run_id}</code>" in html  # the firing names the run it made
    row = html[html.index(f'data-schedule="{schedule_id}"') :]
    assert row.index('class="last-firing"') < row.index("UTC") < row.index('class="next-firing"')


def test_another_tenants_schedules_and_runs_are_not_shown(rt, client, make_tenant):
    acme, other = make_tenant("acme"), make_tenant("other")
    schedule_id, run_id = _schedule_with_a_firing(rt, acme.tenant_id)
    sign_in(client, other.key)
    html = client.get("/ui/finetunes").text
    assert schedule_id not in html and run_id not in html
    assert "No schedules" in html and "No runs" in html


def test_the_page_needs_a_session(client):
    response = client.get("/ui/finetunes", follow_redirects=False)
    assert response.status_code == 303 and response.headers["location"] == "/ui"
