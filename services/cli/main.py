"""Entry point of the `dream` command: every command module registers onto the app, then it runs."""

from __future__ import annotations

import sys

from services.cli import (  # noqa: F401
    admin,
    dataset,
    finetune,
    jobs,
    objects,
    reconstruct,
    scene,
    servers,
    stages,
)
from services.cli.app import app


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)
