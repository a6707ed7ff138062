"""The HTTP API (FastAPI): uploads, job status, artifacts, health, metrics."""
