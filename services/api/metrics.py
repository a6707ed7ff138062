"""Prometheus metrics of the API process."""

from __future__ import annotations

from prometheus_client import Counter, Histogram

HTTP_REQUESTS = Counter("dream_http_requests_total", "HTTP requests", ["method", "route", "status"])
HTTP_LATENCY = Histogram("dream_http_request_seconds", "HTTP request latency", ["method", "route"])
JOBS_SUBMITTED = Counter("dream_jobs_submitted_total", "jobs created through the API")
UPLOAD_BYTES = Counter("dream_upload_bytes_total", "video bytes accepted through the API")
