"""The job-status read path's pure parts: ETag comparison, the body cache's invalidation, the
event-stream snapshot digest and the CLI's SSE parser."""

from __future__ import annotations

from pydantic import BaseModel

from services.api import job_status
from services.api.dashboard.cache import TtlCache
from services.cli.jobs import sse_events


class _Body(BaseModel):
    status: str


def test_etag_is_strong_stable_and_matches_lists_and_weak_forms():
    a, b = job_status.encode(_Body(status="queued")), job_status.encode(_Body(status="queued"))
    assert a == b and a.etag.startswith('"') and a.body == b'{"status":"queued"}'
    assert job_status.encode(_Body(status="running")).etag != a.etag
    assert job_status.etag_matches(a.etag, a.etag)
    assert job_status.etag_matches(f'"other", W/{a.etag}', a.etag)
    assert job_status.etag_matches("*", a.etag)
    assert not job_status.etag_matches(None, a.etag)
    assert not job_status.etag_matches('"other"', a.etag)


def test_invalidate_matching_drops_only_the_matching_keys():
    now = [0.0]
    cache: TtlCache[tuple, int] = TtlCache(10.0, clock=lambda: now[0])
    for key in [("t1", "job", "j1"), ("t1", "list", None), ("t2", "job", "j1")]:
        cache.get_or_compute(key, lambda: 1)
    cache.invalidate_matching(lambda k: k[0] == "t1")
    assert cache.peek(("t1", "job", "j1")) == (False, None)
    assert cache.peek(("t1", "list", None)) == (False, None)
    assert cache.peek(("t2", "job", "j1")) == (True, 1)


def test_forget_job_drops_that_tenants_job_and_lists_only():
    keys = [
        job_status.job_key("ta", "j1", 1),
        job_status.job_key("ta", "j2", 1),
        job_status.list_key("ta", None, 50, 0),
        job_status.job_key("tb", "j1", 1),
        job_status.list_key("tb", None, 50, 0),
    ]
    for key in keys:
        job_status._BODIES.get_or_compute(key, lambda: job_status.encode(_Body(status="x")))
    job_status.forget_job("ta", "j1")
    assert [job_status._BODIES.peek(k)[0] for k in keys] == [False, True, False, True, True]


def _summary(status="running", eta=10.0, counts=None):
    return {
        "id": "j",
        "status": status,
        "error": None,
        "stage_summary": [
            {"stage": "a", "state": "running", "counts": counts or {"running": 1}, "eta_s": eta}
        ],
    }


def test_watch_digest_moves_with_counts_and_status_not_with_the_eta():
    base = job_status.watch_snapshot(_summary())
    assert job_status.watch_snapshot(_summary(eta=3.0)).digest == base.digest
    assert job_status.watch_snapshot(_summary(counts={"succeeded": 1})).digest != base.digest
    done = job_status.watch_snapshot(_summary(status="succeeded"))
    assert done.digest != base.digest and done.terminal and not base.terminal
    assert job_status.watch_snapshot(None) is None


def test_sse_parser_joins_data_lines_and_skips_comments():
    lines = ["retry: 2000", "", ": keepalive", "", "event: job", 'data: {"a":', "data: 1}", ""]
    lines += ["data: plain", "", "event: done", 'data: {"status":"failed"}', ""]
    assert list(sse_events(lines)) == [
        ("job", '{"a":\n1}'),
        ("message", "plain"),
        ("done", '{"status":"failed"}'),
    ]
