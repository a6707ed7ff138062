"""The dashboard against real Postgres, Redis and MinIO, an API server and a worker process:
live progress recorded while a shard runs, the sign-in session over HTTP, and the browser
acceptance test in Debian's Chromium (headless, through selenium and chromium-driver; nothing
is downloaded): a job page moving through its stages without a reload, cancel, tenant
isolation. Screenshots go to build/test-artifacts/."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select

from services.core.dag import Queue
from services.store.models import StageRun
from tests.integration.conftest import ROOT, start_api, stop_process, wait_for
from tests.integration.helpers import job_finished, job_state, node, submit_dag

SESSION_SECRET = "integration-dashboard-session-secret-0123456789"
ARTIFACTS = ROOT / "build" / "test-artifacts"
CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
# debug_sleep -> debug_fanout x3 -> debug_collect: several stages, seconds each.
MOVING_DAG = [
    node("debug_sleep"),
    node("debug_fanout", 3, after=("debug_sleep",)),
    node("debug_collect", after=("debug_fanout",)),
]
# A stage on a queue no worker of these tests listens to: the job waits until cancelled.
WAITING_DAG = [node("debug_sleep", queue=Queue.RENDER)]


@pytest.fixture
def ui_api(settings, tmp_path):
    server = start_api(tmp_path, DREAM_SESSION_SECRET=SESSION_SECRET)
    yield server
    stop_process(server.process)


def _signed_in_client(api, key: str) -> httpx.Client:
    client = httpx.Client(base_url=api.url, timeout=30, follow_redirects=True)
    form = client.get("/ui")
    token = re.search(r'name="csrf_token" value="([^"]+)"', form.text).group(1)
    response = client.post("/ui/login", data={"api_key": key, "csrf_token": token})
    assert response.status_code == 200 and "Jobs" in response.text, response.text[:500]
    return client


def test_progress_is_recorded_while_the_shard_runs(runtime, workers, make_tenant, small_video):
    tenant = make_tenant()
    workers.start("tamp", "progress", DEBUG_SLEEP_S="5")
    job_id = submit_dag(runtime, tenant.tenant_id, small_video, [node("debug_sleep")])

    seen: list[tuple[float, str]] = []

    def running_with_progress():
        with runtime.session() as s:
            row = s.scalar(select(StageRun).where(StageRun.job_id == job_id))
            moved = not seen or seen[-1][0] != row.progress
            if row.state == "running" and row.progress is not None and moved:
                seen.append((row.progress, row.progress_message))
            return len(seen) >= 3

    wait_for(running_with_progress, timeout=60, interval=0.2, what="three progress writes")
    assert all(0.0 <= f < 1.0 and msg == "sleeping" for f, msg in seen)
    assert [f for f, _ in seen] == sorted(f for f, _ in seen)
    job = wait_for(lambda: job_finished(runtime, job_id), timeout=60, what="job end")
    assert job.status == "succeeded", workers.log_of("progress")[-3000:]
    _, [row] = job_state(runtime, job_id)
    assert row.progress_at is not None and row.started_at <= row.progress_at <= row.finished_at


def test_sessions_over_http_isolate_tenants_and_end_with_the_key(
    ui_api, runtime, make_tenant, small_video
):
    acme, other = make_tenant("acme"), make_tenant("other")
    job_id = submit_dag(runtime, acme.tenant_id, small_video, WAITING_DAG)
    mine = _signed_in_client(ui_api, acme.key)
    assert job_id in mine.get("/ui").text
    cookie = mine.cookies.get("dream_session")
    assert cookie and acme.key not in cookie
    page = mine.get(f"/ui/jobs/{job_id}")
    assert page.status_code == 200 and 'id="dag"' in page.text
    theirs = _signed_in_client(ui_api, other.key)
    assert theirs.get(f"/ui/jobs/{job_id}").status_code == 404
    assert theirs.get(f"/ui/jobs/{job_id}/events").status_code == 404
    assert job_id not in theirs.get("/ui").text
    anonymous = httpx.get(f"{ui_api.url}/ui/jobs/{job_id}", follow_redirects=False)
    assert anonymous.status_code == 303 and anonymous.headers["location"] == "/ui"
    with mine.stream("GET", f"/ui/jobs/{job_id}/events") as events:
        assert events.headers["content-type"].startswith("text/event-stream")
        first = next(line for line in events.iter_lines() if line.startswith("event: "))
        assert first == "event: update"


def _chrome():
    if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
        pytest.fail(
            "the browser test needs Debian's chromium and chromium-driver "
            "(deploy/scripts/install-deps.sh installs them)",
            pytrace=False,
        )
    from selenium import webdriver  # dev extra; only this test drives a browser
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu"):
        options.add_argument(arg)
    options.add_argument("--window-size=1280,1600")
    return webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)


def _sign_in(driver, api, key: str) -> None:
    from selenium.webdriver.common.by import By

    driver.delete_all_cookies()
    driver.get(f"{api.url}/ui")
    driver.find_element(By.ID, "api_key").send_keys(key)
    driver.find_element(By.ID, "signin").click()
    wait_for(lambda: "Jobs" in driver.title, timeout=15, what="the job list")


def _text_of(driver, element_id: str) -> str | None:
    """The element's text, None while it is missing (e.g. during a navigation)."""
    return driver.execute_script(
        "const e = document.getElementById(arguments[0]); return e ? e.textContent.trim() : null;",
        element_id,
    )


def _stage_state(driver, stage: str) -> str:
    return driver.execute_script(
        "const c = document.querySelector(`td.stage-state[data-stage='${arguments[0]}']`);"
        "return c ? c.textContent.trim() : null;",
        stage,
    )


def test_browser_watches_a_job_move_cancels_another_and_is_isolated(
    ui_api, runtime, workers, make_tenant, small_video
):
    from selenium.webdriver.common.by import By

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    acme, other = make_tenant("acme"), make_tenant("other")
    driver = _chrome()
    try:
        _sign_in(driver, ui_api, acme.key)
        moving = submit_dag(runtime, acme.tenant_id, small_video, MOVING_DAG)
        waiting = submit_dag(runtime, acme.tenant_id, small_video, WAITING_DAG)
        driver.get(f"{ui_api.url}/ui")
        assert moving in driver.page_source and waiting in driver.page_source
        driver.save_screenshot(str(ARTIFACTS / "dashboard-jobs.png"))

        driver.get(f"{ui_api.url}/ui/jobs/{moving}")
        driver.execute_script("window.__dreamNoReload = 'kept';")
        before = _stage_state(driver, "debug_collect")
        assert before == "pending", before
        workers.start("tamp", "ui", DEBUG_SLEEP_S="3")  # starts moving only once we watch
        wait_for(
            lambda: _stage_state(driver, "debug_sleep") == "running",
            timeout=60,
            what="debug_sleep running on the page",
        )
        driver.save_screenshot(str(ARTIFACTS / "dashboard-job-running.png"))
        wait_for(
            lambda: _stage_state(driver, "debug_collect") == "succeeded",
            timeout=90,
            what="debug_collect succeeded on the page",
        )
        wait_for(
            lambda: driver.execute_script("return document.body.dataset.finished") == "true",
            timeout=15,
            what="the finished page's details",
        )
        assert _text_of(driver, "job-status") == "succeeded"
        assert driver.execute_script("return window.__dreamNoReload") == "kept"
        assert (
            driver.execute_script("return performance.getEntriesByType('navigation').length") == 1
        )
        assert int(driver.execute_script("return document.body.dataset.updates")) >= 2
        for section in ("funnel", "costs-section", "cost-plot", "contact-sheet"):
            assert driver.find_element(By.ID, section).is_displayed(), section
        assert driver.find_elements(By.CSS_SELECTOR, "#cost-plot svg")
        assert driver.find_elements(By.CSS_SELECTOR, "#dag svg g[data-state='succeeded']")
        assert len(driver.find_elements(By.CSS_SELECTOR, "#timeline rect.gantt-bar")) == 5
        driver.save_screenshot(str(ARTIFACTS / "dashboard-job-succeeded.png"))

        driver.get(f"{ui_api.url}/ui/jobs/{waiting}")
        assert _text_of(driver, "job-status") == "queued"
        driver.find_element(By.ID, "cancel").click()
        wait_for(
            lambda: _text_of(driver, "job-status") == "cancelled",
            timeout=15,
            what="the cancelled job",
        )
        assert _text_of(driver, "notice") == "job cancelled"
        assert job_finished(runtime, waiting).status == "cancelled"
        driver.save_screenshot(str(ARTIFACTS / "dashboard-job-cancelled.png"))

        _sign_in(driver, ui_api, other.key)
        driver.get(f"{ui_api.url}/ui/jobs/{moving}")
        assert _text_of(driver, "not-found") == f"job {moving} not found"
        assert "debug_collect" not in driver.page_source
        driver.save_screenshot(str(ARTIFACTS / "dashboard-other-tenant-404.png"))
    except Exception:
        driver.save_screenshot(str(ARTIFACTS / "dashboard-failure.png"))
        shutil.copy(ui_api.log, ARTIFACTS / "dashboard-api.log")
        raise
    finally:
        driver.quit()
