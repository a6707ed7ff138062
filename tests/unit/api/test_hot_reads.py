"""The status reads' fast lane and the request metrics as plain ASGI layers: a hit is the bytes the
route cached for the same tenant and key, everything else reaches the app behind it."""

from __future__ import annotations

import asyncio

import pytest
from prometheus_client import REGISTRY
from pydantic import BaseModel
from starlette.requests import Request

from services.api import job_status
from services.api.hot_reads import HotStatusReads, RequestMetrics
from services.settings import Settings
from services.store.models import Tenant
from services.store.repo import hash_api_key


class _Body(BaseModel):
    status: str


class _Downstream:
    """The app behind the lane: records what reached it and answers 299."""

    def __init__(self) -> None:
        self.paths: list[str] = []

    async def __call__(self, scope, receive, send) -> None:
        self.paths.append(scope["path"])
        await send({"type": "http.response.start", "status": 299, "headers": []})
        await send({"type": "http.response.body", "body": b"app"})


def _scope(path: str, key: str | None, method: str = "GET", query: bytes = b"",
           etag: str | None = None) -> dict:
    headers = [(b"host", b"x")]
    if key is not None:
        headers.append((b"authorization", f"Bearer {key}".encode()))
    if etag is not None:
        headers.append((b"if-none-match", etag.encode()))
    return {"type": "http", "method": method, "path": path, "query_string": query,
            "headers": headers}


def _call(app, path: str, *, key: str | None = None, **kwargs) -> tuple[int, dict, bytes]:
    scope = _scope(path, key, **kwargs)
    sent: list[dict] = []

    async def receive():
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message):
        sent.append(message)

    asyncio.run(app(scope, receive, send))
    start = sent[0]
    return start["status"], dict(start["headers"]), b"".join(m.get("body", b"") for m in sent[1:])


def _served_by_the_route(path: str, query: bytes, key: tuple, body: BaseModel):
    """What the routes do: job_status.cached_response for a request of that path and query."""
    request = Request(_scope(path, "key-a", query=query))
    asyncio.run(job_status.cached_response(request, key, lambda: body))
    return job_status.encode(body)


@pytest.fixture
def lane():
    downstream = _Downstream()
    app = RequestMetrics(HotStatusReads(downstream, settings=Settings()))
    job_status._KEYS.get_or_compute(hash_api_key("key-a"), lambda: Tenant(id="tenant-a", name="a"))
    job_status._KEYS.get_or_compute(hash_api_key("key-b"), lambda: Tenant(id="tenant-b", name="b"))
    report = _served_by_the_route("/v1/jobs/j1", b"", job_status.job_key("tenant-a", "j1", 1),
                                  _Body(status="running"))
    listing = _served_by_the_route("/v1/jobs", b"limit=50",
                                   job_status.list_key("tenant-a", None, 50, 0), _Body(status="l"))
    yield app, downstream, report, listing
    for key in ("key-a", "key-b"):
        job_status._KEYS.invalidate(hash_api_key(key))
    job_status.forget_job("tenant-a", "j1")


def _count(route: str, status: str) -> float:
    value = REGISTRY.get_sample_value(
        "dream_http_requests_total", {"method": "GET", "route": route, "status": status}
    )
    return value or 0.0


def test_a_cached_report_and_list_are_answered_without_the_app(lane):
    app, downstream, report, listing = lane
    before = _count("/v1/jobs/{job_id}", "200")
    status, headers, body = _call(app, "/v1/jobs/j1", key="key-a")
    assert (status, body) == (200, report.body)
    assert headers[b"etag"] == report.etag.encode()
    assert headers[b"content-type"] == b"application/json"
    assert headers[b"content-length"] == str(len(report.body)).encode()
    assert _call(app, "/v1/jobs", key="key-a", query=b"limit=50")[2] == listing.body
    assert downstream.paths == []
    assert _count("/v1/jobs/{job_id}", "200") == before + 1  # counted under the route's name


def test_if_none_match_of_the_cached_tag_is_304_without_a_body(lane):
    app, downstream, report, _ = lane
    status, headers, body = _call(app, "/v1/jobs/j1", key="key-a", etag=f'"x", {report.etag}')
    assert (status, body) == (304, b"") and headers[b"etag"] == report.etag.encode()
    assert b"content-length" not in headers and downstream.paths == []


@pytest.mark.parametrize(
    ("path", "kwargs"),
    [
        ("/v1/jobs/j1", {"key": "key-b"}),  # another tenant's key: not its cache entry
        ("/v1/jobs/j1", {"key": "key-unknown"}),  # a key not accepted lately
        ("/v1/jobs/j1", {}),  # no key: the route answers the 401
        ("/v1/jobs/j2", {"key": "key-a"}),  # not cached
        ("/v1/jobs/j1", {"key": "key-a", "query": b"stages_limit=5"}),  # another request
        ("/v1/jobs", {"key": "key-a"}),  # the route saw ?limit=50 only
        ("/v1/jobs/j1", {"key": "key-a", "method": "DELETE"}),
        ("/v1/jobs/j1/events", {"key": "key-a"}),
        ("/v1/jobs/", {"key": "key-a"}),
        ("/v1/jobsx", {"key": "key-a"}),
    ],
)
def test_everything_else_reaches_the_app(lane, path, kwargs):
    app, downstream, _, _ = lane
    assert _call(app, path, **kwargs)[:1] == (299,)
    assert downstream.paths == [path]


def test_a_forgotten_job_reaches_the_app_again(lane):
    app, downstream, _, _ = lane
    job_status.forget_job("tenant-a", "j1")
    assert _call(app, "/v1/jobs/j1", key="key-a")[0] == 299
    assert _call(app, "/v1/jobs", key="key-a", query=b"limit=50")[0] == 299
    assert downstream.paths == ["/v1/jobs/j1", "/v1/jobs"]


def test_an_exception_before_the_response_is_counted_as_500():
    async def broken(scope, receive, send):
        raise RuntimeError("boom")

    before = _count("unmatched", "500")
    with pytest.raises(RuntimeError):
        _call(RequestMetrics(broken), "/nowhere")
    assert _count("unmatched", "500") == before + 1


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def clocked(monkeypatch):
    """job_status's key and body caches on a clock the test moves."""
    from services.api.dashboard.cache import TtlCache

    clock = _Clock()
    keys = TtlCache(job_status.KEY_TTL_S, clock=clock)
    bodies = TtlCache(job_status.STATUS_TTL_S, clock=clock)
    monkeypatch.setattr(job_status, "_KEYS", keys)
    monkeypatch.setattr(job_status, "_BODIES", bodies)
    return clock, keys, bodies


def _drain(calls):
    """Runs the lookups on one event loop and waits for the background reads they started."""

    async def run():
        results = [call() for call in calls]
        while job_status._tasks:
            await asyncio.gather(*list(job_status._tasks))
        return results

    return asyncio.run(run())


def test_a_body_in_steady_demand_is_read_again_before_it_expires(clocked):
    clock, _, bodies = clocked
    reads = []

    def compute():
        reads.append(clock.t)
        return job_status.encode(_Body(status=f"read {len(reads)}"))

    key = job_status.job_key("t", "j", 1)
    bodies.put(key, compute(), clock.t)
    job_status._REQUESTS.put(("t", "/v1/jobs/j", b""), job_status.Served(key, compute),
                             job_status._REQUESTS.now())
    try:
        lookup = [lambda: job_status.cached_body_for("t", "/v1/jobs/j", b"")] * 3
        assert [e.body for e in _drain(lookup)] == [b'{"status":"read 1"}'] * 3
        assert len(reads) == 1  # younger than half the TTL: no read
        clock.t += job_status.STATUS_TTL_S * 0.6
        assert [e.body for e in _drain(lookup)] == [b'{"status":"read 1"}'] * 3
        assert len(reads) == 2  # one background read for the three requests
        clock.t += job_status.STATUS_TTL_S * 0.6  # the first read has expired; the second not
        assert _drain(lookup[:1])[0].body == b'{"status":"read 2"}'
        clock.t += job_status.STATUS_TTL_S  # nobody asked meanwhile: it expires
        assert _drain(lookup[:1]) == [None]
    finally:
        job_status._REQUESTS.invalidate(("t", "/v1/jobs/j", b""))


def test_a_change_during_a_background_read_wins(clocked):
    clock, _, bodies = clocked
    key = job_status.job_key("t", "j", 1)
    stale = job_status.encode(_Body(status="before"))

    def compute_during_a_cancel():
        job_status.forget_job("t", "j")  # a change made through this process meanwhile
        return stale

    bodies.put(key, stale, clock.t)
    job_status._REQUESTS.put(
        ("t", "/v1/jobs/j", b""), job_status.Served(key, compute_during_a_cancel),
        job_status._REQUESTS.now(),
    )
    try:
        clock.t += job_status.STATUS_TTL_S * 0.6
        _drain([lambda: job_status.cached_body_for("t", "/v1/jobs/j", b"")])
        assert bodies.peek(key) == (False, None)  # the route computes it afresh
    finally:
        job_status._REQUESTS.invalidate(("t", "/v1/jobs/j", b""))


def test_a_key_revoked_meanwhile_is_dropped_by_its_background_lookup(clocked, monkeypatch):
    clock, keys, _ = clocked
    tenant = Tenant(id="t", name="t")
    answers = {hash_api_key("k-kept"): tenant, hash_api_key("k-revoked"): None}
    monkeypatch.setattr(job_status, "tenant_for_key_hash", lambda digest, _: answers[digest])
    for key in answers:
        keys.put(key, tenant, clock.t)
    clock.t += job_status.KEY_TTL_S * 0.6
    found = _drain([lambda: job_status.cached_key_tenant("Bearer k-kept", None),
                    lambda: job_status.cached_key_tenant("Bearer k-revoked", None)])
    assert found == [tenant, tenant]  # both were accepted less than KEY_TTL_S ago
    clock.t += job_status.KEY_TTL_S * 0.6  # past the first lookup's TTL, not the second's
    found = _drain([lambda: job_status.cached_key_tenant("Bearer k-kept", None),
                    lambda: job_status.cached_key_tenant("Bearer k-revoked", None),
                    lambda: job_status.cached_key_tenant("Bearer nobody", None)])
    assert found == [tenant, None, None]
