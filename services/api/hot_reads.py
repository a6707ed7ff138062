"""Two plain ASGI layers around the FastAPI app: the request metrics, and the status reads'
fast lane.

The fast lane answers `GET /v1/jobs/{id}` and `GET /v1/jobs` (what dashboards and pollers send
over and over) from job_status's caches before FastAPI routes the request: when the caller's key
was accepted lately and the route answered this tenant the same path and query string less than
STATUS_TTL_S ago, the answer is the bytes and ETag the route encoded, with no routing, validation,
dependency resolution or Request object. On a miss (a new key, an expired body, another query)
the request goes on to the route, which computes and caches it; a hit is therefore only ever
something the route itself served to the same tenant for the same request."""

from __future__ import annotations

import time

from services.api import job_status
from services.api.metrics import HTTP_LATENCY, HTTP_REQUESTS
from services.settings import Settings

# Where the fast lane writes the route it answered for, so the metrics name it as FastAPI would.
ROUTE_KEY = "dream.route"
_JOBS = "/v1/jobs"
_JOB_ROUTE = "/v1/jobs/{job_id}"


class RequestMetrics:
    """Counts every HTTP response by (method, route template, status) and observes the time to
    its first byte (an event stream counts once, when it starts)."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        started = False

        def observe(status: int) -> None:
            route = scope.get("route")
            path = getattr(route, "path", None) or scope.get(ROUTE_KEY, "unmatched")
            method = scope["method"]
            HTTP_REQUESTS.labels(method, path, str(status)).inc()
            HTTP_LATENCY.labels(method, path).observe(time.perf_counter() - start)

        async def send_observed(message) -> None:
            nonlocal started
            if message["type"] == "http.response.start" and not started:
                started = True
                observe(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_observed)
        finally:
            if not started:  # an exception escaped before any response: the server sends a 500
                observe(500)


class HotStatusReads:
    """The fast lane (see the module docstring); everything else passes straight through."""

    def __init__(self, app, *, settings: Settings) -> None:
        self.app = app
        self._settings = settings

    async def __call__(self, scope, receive, send) -> None:
        hit = self._hit(scope) if scope["type"] == "http" else None
        if hit is None:
            await self.app(scope, receive, send)
            return
        route, status, headers, body = hit
        scope[ROUTE_KEY] = route
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})

    def _hit(self, scope) -> tuple[str, int, list, bytes] | None:
        if scope["method"] != "GET":
            return None
        path = scope["path"]
        if path == _JOBS:
            route = _JOBS
        elif path.startswith(_JOBS + "/") and "/" not in path[len(_JOBS) + 1 :]:
            route = _JOB_ROUTE
        else:
            return None
        authorization = if_none_match = None
        for name, value in scope["headers"]:
            if name == b"authorization":
                authorization = value.decode("latin-1")
            elif name == b"if-none-match":
                if_none_match = value.decode("latin-1")
        tenant = job_status.cached_key_tenant(authorization, self._settings)
        if tenant is None:
            return None
        encoded = job_status.cached_body_for(tenant.id, path, scope["query_string"])
        if encoded is None:
            return None
        headers = [(b"etag", encoded.etag.encode()), (b"cache-control", b"private, no-cache")]
        if job_status.etag_matches(if_none_match, encoded.etag):
            return route, 304, headers, b""
        headers += [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(encoded.body)).encode()),
        ]
        return route, 200, headers, encoded.body
