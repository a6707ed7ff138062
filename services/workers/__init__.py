"""Celery app, queues, thin stage adapters, the orchestrator and the embedded executor."""
