"""The per-job dashboard under /ui: server-rendered pages, a session cookie from an API key,
live updates over Server-Sent Events."""

from services.api.dashboard.routes import mount_dashboard

__all__ = ["mount_dashboard"]
