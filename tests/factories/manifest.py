"""Manifest factory: the demo manifest with overrides, as a dict ready for JSON."""

from __future__ import annotations

import copy
import json
from pathlib import Path

DEMO_MANIFEST = Path(__file__).resolve().parent / "workspace_manifest.json"


def make_manifest(**generation) -> dict:
    """The demo manifest with generation overrides, e.g. make_manifest(until="ingest")."""
    data = copy.deepcopy(json.loads(DEMO_MANIFEST.read_text()))
    data["generation"].update(generation)
    return data
