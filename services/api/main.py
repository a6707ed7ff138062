"""ASGI entry point for uvicorn: `services.api.main:app`."""

import gc

from services.api.app import create_app

app = create_app()
# The ~140k objects of the imports and the app live as long as the process: frozen out of the
# cyclic collector's way, a full collection under load scans what requests allocated instead of
# stalling every request in flight for ~70 ms (measured here; bench/backbone.py's p99).
gc.collect()
gc.freeze()
